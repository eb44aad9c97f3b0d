"""The trial plan without Ray: every trial runs with its own seed and its own out_dir, whatever the base says.

Only a Ray test used to catch a plan that dropped the per-trial ``train.seed`` override (every seed of a grid
point would then train the base config's seed: the "mean ± std over seeds" would be one run repeated).
"""

from __future__ import annotations

from pathlib import Path

import yaml

from acfnet.config import load_config
from orchestrate.spec import tracking_overrides
from orchestrate.sweep import prepare
from tests.orchestrate.conftest import write_tiny_sweep

BASE_SEED = 11


def _sweep(tmp_path: Path) -> Path:
    path = write_tiny_sweep(tmp_path, name="plan", seeds=[3, 5])
    base = yaml.safe_load((tmp_path / "base.yaml").read_text())
    base["train"]["seed"] = BASE_SEED  # a base seed the trials must not inherit
    (tmp_path / "base.yaml").write_text(yaml.safe_dump(base))
    return path


def test_every_trial_gets_its_seed_and_out_dir(tmp_path: Path) -> None:
    spec, resolved = prepare(_sweep(tmp_path))
    assert [(r.plan.point["loss.sigma"], r.plan.seed) for r in resolved] == [(0.8, 3), (0.8, 5), (1.2, 3), (1.2, 5)]
    for item in resolved:
        plan = item.plan
        assert item.overrides["train.seed"] == plan.seed
        assert item.flat["train.seed"] == str(plan.seed)
        assert item.flat["out_dir"] == str(plan.out_dir) and plan.out_dir.parent == spec.trials_dir
        # What a Ray trial receives (the payload's override strings) loads to the same seed and folder.
        strings = item.override_strings(tracking_overrides(spec, plan, "run", "parent"))
        assert f"train.seed={plan.seed}" in strings
        cfg = load_config(spec.base, strings)
        assert cfg.train.seed == plan.seed and Path(cfg.out_dir) == plan.out_dir
    assert len({r.plan.out_dir for r in resolved}) == len(resolved)


def test_trials_of_one_grid_point_differ_only_in_seed_and_folder(tmp_path: Path) -> None:
    _, resolved = prepare(_sweep(tmp_path))
    first, second, other = (r.flat for r in resolved[:3])  # other: the next grid point, the first one's seed
    assert resolved[0].plan.point == resolved[1].plan.point
    per_trial = {"out_dir", "tracking.run_name"}  # the trial's own folder and MLflow run name
    assert {k for k in set(first) | set(second) if first.get(k) != second.get(k)} == {"train.seed", *per_trial}
    assert {k for k in set(first) | set(other) if first.get(k) != other.get(k)} == {"loss.sigma", *per_trial}
