"""The overhead script's interval union (``scripts/sweep_overhead.py``): the time at least one trial ran."""

from __future__ import annotations

import importlib.util
from pathlib import Path

from hypothesis import given
from hypothesis import strategies as st

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("acfnet_sweep_overhead", ROOT / "scripts" / "sweep_overhead.py")
overhead = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(overhead)


def test_union_of_known_intervals():
    assert overhead._union_seconds([]) == 0
    assert overhead._union_seconds([(0, 10), (5, 15), (20, 30)]) == 25  # overlap counted once, gap not at all
    assert overhead._union_seconds([(20, 30), (0, 10), (10, 12)]) == 22  # touching intervals, any order


@given(st.lists(st.tuples(st.integers(0, 200), st.integers(0, 50)).map(lambda t: (t[0], t[0] + t[1])),
                max_size=12))
def test_union_equals_the_covered_unit_cells(intervals):
    covered = {cell for start, end in intervals for cell in range(start, end)}
    assert overhead._union_seconds(intervals) == len(covered)
