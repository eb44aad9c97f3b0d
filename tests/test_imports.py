"""Imports stay cheap: acfnet's packages and orchestrate.spec load no Ray, MLflow or matplotlib."""

from __future__ import annotations

from tests.fresh_process import heavy_modules_loaded_by, heavy_modules_loaded_running


def test_core_imports_do_not_load_heavy_packages() -> None:
    modules = ["acfnet", "acfnet.reference", "acfnet.functional", "acfnet.models", "acfnet.data", "acfnet.engine",
               "acfnet.evaluation", "acfnet.config", "acfnet.objective", "orchestrate.spec"]
    assert heavy_modules_loaded_by(modules) == []


def test_the_fresh_process_check_sees_a_heavy_import() -> None:
    # The checks above can fail: an import that does pull in matplotlib is reported.
    assert heavy_modules_loaded_by(["json", "matplotlib"]) == ["matplotlib"]


def test_a_sweep_dry_run_imports_no_torch() -> None:
    # Reading a sweep and validating every trial's config (model, loss, data sections) is pure config work:
    # `python -m orchestrate.sweep ... --dry-run` stays instant because no section module imports torch.
    code = ("from orchestrate.sweep import main\n"
            "assert main(['sweeps/ablation.yaml', '--smoke', '--dry-run']) == 0\n"
            "assert main(['sweeps/sigma.yaml', '--smoke', '--dry-run']) == 0\n")
    assert heavy_modules_loaded_running(code, ("torch", "cv2", "ray", "mlflow", "matplotlib")) == []
