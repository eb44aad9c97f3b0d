"""Errors that tell the user what is wrong, where, and how to fix it."""

from __future__ import annotations


class AcfnetError(Exception):
    """Base class of every error acfnet raises on purpose."""


class ConfigError(AcfnetError, ValueError):
    """A configuration value is invalid.

    ``key`` is the dotted key path (``loss.sigma``), ``source`` the file it came from (or ``None`` for a
    default / command-line value). The message always names both and says what would be valid.
    """

    def __init__(self, key: str, message: str, source: str | None = None) -> None:
        self.key = key
        self.source = source
        where = f" (in {source})" if source else ""
        super().__init__(f"{key}{where}: {message}")


class DataError(AcfnetError, ValueError):
    """A data file or dataset layout is wrong. The message names the file or folder and what was expected."""


class CheckpointError(AcfnetError, ValueError):
    """A checkpoint is missing, truncated, or belongs to another architecture."""
