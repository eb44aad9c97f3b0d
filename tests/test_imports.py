"""Imports stay cheap: acfnet's packages, orchestrate.spec, .console and .ui load no Ray, MLflow or matplotlib."""

from __future__ import annotations

import pytest

from tests.fresh_process import heavy_modules_loaded_by, heavy_modules_loaded_running


def test_core_imports_do_not_load_heavy_packages() -> None:
    modules = ["acfnet", "acfnet.reference", "acfnet.functional", "acfnet.models", "acfnet.data", "acfnet.engine",
               "acfnet.evaluation", "acfnet.config", "acfnet.objective", "orchestrate.spec", "orchestrate.console",
               "orchestrate.ui"]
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


def test_package_exports_resolve_on_first_use_to_the_defining_module() -> None:
    import acfnet.models
    import acfnet.objective
    from acfnet.models.stereo import build_model
    from acfnet.objective.levels import AcfLoss

    assert acfnet.models.build_model is build_model and acfnet.objective.AcfLoss is AcfLoss
    assert "build_model" in acfnet.models.__all__ and "AcfLoss" in acfnet.objective.__all__
    with pytest.raises(AttributeError, match=r"acfnet\.models' has no attribute 'nope'"):
        acfnet.models.nope  # noqa: B018


def test_config_sections_import_no_torch() -> None:
    # The packages export lazily, so their config modules (read by load_config) cost no torch import.
    loaded = heavy_modules_loaded_running(
        "import acfnet.models.config, acfnet.objective.config, acfnet.data.config, acfnet.config", ("torch",))
    assert loaded == []
