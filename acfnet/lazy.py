"""Package exports imported on first use (PEP 562), so that importing a package's pure config module costs
no torch import: ``__getattr__, __all__ = lazy_exports(__name__, {"module": ("Name", ...), ...})``."""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Mapping, Sequence
from typing import Any


def lazy_exports(package: str, exports: Mapping[str, Sequence[str]]) -> tuple[Callable[[str], Any], list[str]]:
    """A module ``__getattr__`` that imports each name of ``exports`` (a submodule of ``package`` → the names
    taken from it) on first access and caches it, and ``__all__``."""
    home = {name: module for module, names in exports.items() for name in names}

    def __getattr__(name: str) -> Any:
        if name in home:
            value = getattr(importlib.import_module(f"{package}.{home[name]}"), name)
            setattr(sys.modules[package], name, value)
            return value
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    return __getattr__, sorted(home)
