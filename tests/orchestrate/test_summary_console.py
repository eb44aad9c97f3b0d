"""The printed summary: the checkpoint and MLflow run-id columns, and grid values written as the trial ids write
them (``sigma=2`` and 2, not 2.0)."""

from __future__ import annotations

import math
import re

from hypothesis import given
from hypothesis import strategies as st

from orchestrate.report import ablation_columns, console_table, display_value
from orchestrate.spec import _slug_value, expand_trials
from tests.orchestrate.test_report import make_spec, rows_for


def test_console_summary_has_best_trial_checkpoint_and_run_id_columns(tmp_path):
    spec = make_spec(tmp_path)
    rows = rows_for(spec)
    for row in rows:  # checkpoints inside the storage folder print relative to it
        row.checkpoint = str(spec.storage / "trials" / row.trial_id / "best.pt")
    text = console_table(spec, rows)
    header, first = text.splitlines()[:2]
    assert re.search(r"seeds\s+best trial\s+checkpoint\s+MLflow run$", header), header
    best = min(rows, key=lambda r: r.value)
    assert best.trial_id in first and f"trials/{best.trial_id}/best.pt" in first and best.run_id in first
    assert str(spec.storage) not in text


def test_summary_writes_grid_values_as_the_trial_ids_do(tmp_path):
    spec = make_spec(tmp_path)
    assert 2.0 in [v[0] for v in spec.axes[0].values]  # loss.sigma 2.0 (a float): the id says sigma=2
    rows = rows_for(spec)
    ids = {r.trial_id for r in rows}
    assert any("sigma=2_" in i for i in ids)
    table = console_table(spec, rows)
    sigma_cells = {line.split()[1] for line in table.splitlines()[1:]}
    assert sigma_cells == {"0.8", "1.2", "2"}
    assert ablation_columns(spec, rows)["sigma"].count("2") == 2  # both zip points at σ = 2


@given(st.floats(allow_nan=False, allow_infinity=False, width=64))
def test_display_value_is_exact_and_matches_the_id_where_the_id_is_exact(value):
    text = display_value(value)
    assert float(text) == value  # nothing lost
    slug = _slug_value(value)
    try:
        exact_slug = float(slug) == value
    except ValueError:
        exact_slug = False
    if exact_slug:
        assert text == slug


def test_ablation_columns_are_the_grid_point_table(tmp_path):
    spec = make_spec(tmp_path)
    rows = rows_for(spec)
    rows[0].status, rows[0].value = "failed", None
    table = ablation_columns(spec, rows)
    n_points = len(expand_trials(spec)) // len(spec.seeds)
    assert set(table) >= {"rank", "sigma", "backbone", "variant", "val/epe mean", "val/epe std", "best trial",
                          "best run id"}
    assert not [name for name in table if "." in name]  # the UI's table viewer shows dotted columns empty
    assert all(len(column) == n_points for column in table.values())
    means = table["val/epe mean"]
    assert means == sorted(means) and not any(m is None or math.isnan(m) for m in means)
    assert table["rank"] == list(range(1, n_points + 1))
