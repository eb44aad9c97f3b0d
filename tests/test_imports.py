"""Imports stay cheap: acfnet's packages and orchestrate.spec load no Ray, MLflow or matplotlib."""

from __future__ import annotations

import subprocess
import sys


def test_core_imports_do_not_load_heavy_packages() -> None:
    code = (
        "import sys\n"
        "import acfnet, acfnet.reference, acfnet.functional, acfnet.models, acfnet.data, acfnet.engine\n"
        "import acfnet.evaluation, acfnet.config, acfnet.objective, orchestrate.spec\n"
        "print(','.join(m for m in ('ray', 'mlflow', 'matplotlib') if m in sys.modules))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "", f"heavy modules imported: {done.stdout.strip()}"
