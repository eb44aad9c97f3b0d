"""Test helper: which heavy packages an import pulls in, checked in a fresh interpreter.

A fresh process is needed because the test session itself may already have imported Ray, MLflow or
matplotlib. The child gets this checkout first on ``PYTHONPATH`` so it imports the code under test.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("ray", "mlflow", "matplotlib")


def heavy_modules_loaded_by(modules: Sequence[str], heavy: Sequence[str] = HEAVY) -> list[str]:
    """The packages of ``heavy`` that ``import <module>`` for every name in ``modules`` loads, in order."""
    return heavy_modules_loaded_running(f"import importlib\nfor name in {list(modules)!r}:\n"
                                        "    importlib.import_module(name)\n", heavy)


def heavy_modules_loaded_running(code: str, heavy: Sequence[str] = HEAVY) -> list[str]:
    """The packages of ``heavy`` in ``sys.modules`` after running ``code`` in a fresh interpreter, in order."""
    code += f"\nimport json, sys\nprint(json.dumps([m for m in {list(heavy)!r} if m in sys.modules]))\n"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO_ROOT), os.environ.get("PYTHONPATH")]))}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False, env=env,
                          cwd=REPO_ROOT, timeout=300)
    if done.returncode != 0:
        raise AssertionError(f"running {code!r} failed in a fresh interpreter:\n{done.stderr}")
    return json.loads(done.stdout.strip().splitlines()[-1])
