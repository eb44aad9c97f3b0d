"""The sweep's live table (orchestrate.console): in-place redraw on a TTY, print-on-change elsewhere, the ETA."""

from __future__ import annotations

import io
import re

import pytest
from hypothesis import given
from hypothesis import strategies as st

from orchestrate.console import (
    ANSI_UP_AND_CLEAR,
    TrialBoard,
    estimate_eta,
    format_duration,
    hidden_native_lines,
    quiet_logs,
)

IDS = ["sigma=0.8_seed=0", "sigma=1.2_seed=0", "sigma=2_seed=0"]
ANSI = re.compile(r"\x1b\[\d*[A-Za-z]")


class FakeClock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


class FakeTerminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def board(stream: io.StringIO, clock: FakeClock, interval_s: float = 10.0) -> TrialBoard:
    return TrialBoard("tiny", "val/epe", "min", trial_ids=IDS, interval_s=interval_s, stream=stream, clock=clock)


def test_every_trial_is_listed_from_the_start_pending_ones_included():
    out, clock = io.StringIO(), FakeClock()
    table = board(out, clock)
    assert table.refresh()
    text = out.getvalue()
    assert all(re.search(rf"{re.escape(t)}\s+PENDING", text) for t in IDS)
    assert "0/3 done, 0 running, 3 pending" in text and "ETA —" in text


def test_on_a_terminal_the_table_is_redrawn_in_place():
    out, clock = FakeTerminal(), FakeClock()
    table = board(out, clock)
    table.refresh()
    first = out.getvalue()
    assert not first.startswith("\x1b")  # nothing to overwrite yet
    lines_drawn = first.count("\n")
    table.started(IDS[0])
    clock.now += 0.1
    assert table.refresh()
    second = out.getvalue()[len(first):]
    assert second.startswith(ANSI_UP_AND_CLEAR.format(n=lines_drawn))  # back over the whole previous copy
    assert re.search(rf"{re.escape(IDS[0])}\s+RUNNING", second)
    # the clock ticks on screen once a second even without events; never more often
    clock.now += 0.5
    assert not table.refresh()
    clock.now += 0.6
    assert table.refresh()


def test_elsewhere_a_copy_is_printed_only_when_something_changed():
    out, clock = io.StringIO(), FakeClock()
    table = board(out, clock, interval_s=10.0)
    assert table.refresh()
    clock.now += 60
    assert not table.refresh()  # same table: not reprinted, however long it has been
    table.started(IDS[1])
    assert table.refresh()  # a status change prints at once
    table.result(IDS[1], step=2, value=3.5)
    clock.now += 1
    assert not table.refresh()  # a new result alone waits for the interval ...
    clock.now += 10
    assert table.refresh()  # ... then prints
    text = out.getvalue()
    assert not ANSI.search(text)
    assert text.count("[tiny]") == 3


def test_eta_arithmetic():
    # nothing finished yet: unknown
    assert estimate_eta([], [5.0], pending=2, concurrency=1) is None
    # all done
    assert estimate_eta([10.0], [], pending=0, concurrency=2) == 0.0
    # mean 10 s; a running trial 4 s in needs 6 s more, two pending need 20 s; two slots share 26 s
    assert estimate_eta([8.0, 12.0], [4.0], pending=2, concurrency=2) == pytest.approx(13.0)
    # a running trial past the mean counts as about to finish, not as negative work
    assert estimate_eta([10.0], [25.0], pending=0, concurrency=1) == 0.0


@given(st.lists(st.floats(0.1, 1e4), min_size=1, max_size=8), st.lists(st.floats(0, 1e4), max_size=8),
       st.integers(0, 50), st.integers(1, 8))
def test_eta_is_bounded_by_the_work_left(durations, running, pending, concurrency):
    eta = estimate_eta(durations, running, pending, concurrency)
    mean = sum(durations) / len(durations)
    assert 0.0 <= eta <= (len(running) + pending) * mean / concurrency + 1e-6
    assert estimate_eta(durations, running, pending + 1, concurrency) >= eta


def test_board_eta_from_finished_trials_and_the_remaining_count():
    out, clock = io.StringIO(), FakeClock()
    table = board(out, clock)
    table.started(IDS[0])
    table.started(IDS[1])  # two at once: concurrency 2
    clock.now += 30
    table.finished(IDS[0])
    clock.now += 10
    # mean duration 30 s; IDS[1] has run 40 s (0 s left); IDS[2] pending (30 s): 30 s over 2 slots
    assert table.eta() == pytest.approx(15.0)
    assert "ETA 15s" in table.header()


def test_format_duration():
    assert [format_duration(s) for s in (None, 0.4, 42, 185, 7620)] == ["—", "0s", "42s", "3m05s", "2h07m"]


def test_quiet_logs_hides_ray_and_mlflow_info_lines_unless_verbose():
    import logging

    names = ("mlflow.store.db.utils", "alembic", "ray")
    saved = {n: logging.getLogger(n).level for n in names}
    try:
        for name in names:
            logging.getLogger(name).setLevel(logging.INFO)
        quiet_logs(verbose=True)
        assert all(logging.getLogger(n).level == logging.INFO for n in names)
        quiet_logs(verbose=False)
        assert all(not logging.getLogger(n).isEnabledFor(logging.INFO) for n in names)
    finally:
        for name, level in saved.items():
            logging.getLogger(name).setLevel(level)


def test_hidden_native_lines_drops_only_the_named_lines_whoever_writes_them(capfd):
    import os
    import subprocess
    import sys

    with hidden_native_lines(["new authentication token"]):
        os.write(2, b"first\n[I auth.cc:421] Generated new authentication token and saved to /x\n")
        subprocess.run([sys.executable, "-c", "import sys; sys.stderr.write('from a child\\n')"], check=True)
        os.write(2, b"second\n")
    with hidden_native_lines(["new authentication token"], enabled=False):
        os.write(2, b"verbose: Generated new authentication token\n")
    assert capfd.readouterr().err == "first\nfrom a child\nsecond\nverbose: Generated new authentication token\n"


class FakeTrial:
    def __init__(self, trial_id: str) -> None:
        self.config = {"trial": {"trial_id": trial_id}}


def test_the_tune_callback_feeds_the_board_prints_to_the_sweeps_stream_and_pickles(monkeypatch):
    import pickle

    from orchestrate import tune_glue
    from orchestrate.tune_glue import ProgressTable

    out = io.StringIO()
    monkeypatch.setitem(tune_glue.OUTPUT, "stream", out)
    table = ProgressTable("tiny", "val/epe", "min", IDS, interval_s=0.0)
    table.on_trial_start(0, [], FakeTrial(IDS[0]))
    table.on_trial_result(1, [], FakeTrial(IDS[0]), {"step": 2, "val/epe": 3.25})
    table.on_trial_result(2, [], FakeTrial(IDS[0]), {"step": 4, "val/epe": 3.5})
    table.on_trial_recover(3, [], FakeTrial(IDS[1]))
    table.on_trial_complete(4, [], FakeTrial(IDS[0]))
    table.on_trial_error(5, [], FakeTrial(IDS[1]))
    rows = table.board.rows
    assert (rows[IDS[0]].status, rows[IDS[0]].step, rows[IDS[0]].value, rows[IDS[0]].best) == ("DONE", 4, 3.5, 3.25)
    assert (rows[IDS[1]].status, rows[IDS[1]].retries) == ("FAILED", 1)
    assert rows[IDS[2]].status == "PENDING"
    assert out.getvalue().count("[tiny]") >= 4 and "1/3 done, 1 failed, 0 running, 1 pending" in out.getvalue()
    pickle.loads(pickle.dumps(table))  # Tune pickles its callbacks with the run config


def test_a_tune_experiment_that_names_the_table_in_its_old_module_still_loads():
    """Tune pickles the sweep's callbacks by reference into the experiment (``tuner.pkl``, read by ``Tuner.restore``
    on every resume): one started when :class:`ProgressTable` lived in ``orchestrate.console`` names it there."""
    import pickle

    from orchestrate.tune_glue import ProgressTable

    table = ProgressTable("tiny", "val/epe", "min", IDS, interval_s=0.0)
    here = pickle.dumps(table, protocol=2)  # protocol 2 names a class as text: "c<module>\n<name>\n"
    assert b"corchestrate.tune_glue\nProgressTable\n" in here
    before = here.replace(b"corchestrate.tune_glue\nProgressTable\n", b"corchestrate.console\nProgressTable\n")
    restored = pickle.loads(before)
    assert type(restored) is ProgressTable and list(restored.board.rows) == IDS


def test_without_trial_ids_pending_trials_are_counted():
    clock = FakeClock()
    table = TrialBoard("tiny", "val/epe", "min", total=3, stream=io.StringIO(), clock=clock)
    table.started("a")
    clock.now += 10
    table.finished("a")
    assert "1/3 done, 0 running, 2 pending" in table.header()
    assert table.eta() == pytest.approx(20.0)  # two trials of 10 s left, one slot
