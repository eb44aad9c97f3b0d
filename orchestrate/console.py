"""What a sweep prints while it runs: the live trial table (:class:`TrialBoard`, fed by the Tune callback
:class:`orchestrate.tune_glue.ProgressTable`), its ETA (:func:`estimate_eta`), and Ray's and MLflow's start-up
chatter hidden unless ``-v`` / ``--verbose`` (:func:`quiet_logs`, :func:`hidden_native_lines`). Imports no Ray.

On a terminal (a TTY) the table redraws itself in place (ANSI cursor-up and clear; ``rich`` is not a dependency);
elsewhere it prints a new copy only when it changed: at once for a status, else at most every ``interval_s``
(docs/sweeps.md, "Running, interrupting, resuming").
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import TextIO

#: Loggers whose INFO lines a sweep hides unless verbose: MLflow's and alembic's database schema creation /
#: migration, Ray's driver-side messages ("Started a local Ray instance.", Tune's "Wrote the latest version ...").
CHATTY_LOGGERS = ("mlflow.store.db.utils", "alembic", "ray", "ray.tune")

#: What Ray's core prints to stderr from C++ while ``ray.init`` runs, hidden unless verbose: the line of a new
#: authentication token (token auth, ``RAY_AUTH_MODE=token``, the first time on a machine).
RAY_INIT_NOISE = ("Generated new authentication token",)

#: Seconds between in-place refreshes of the table on a terminal (elapsed time and ETA tick).
TTY_REFRESH_S = 1.0

ANSI_UP_AND_CLEAR = "\x1b[{n}F\x1b[J"  # cursor to the start of the line n lines up, then clear to the end


@contextlib.contextmanager
def hidden_native_lines(patterns: Sequence[str], *, enabled: bool = True) -> Iterator[None]:
    """Drop the lines containing one of ``patterns`` that anything in this process (C++ included) writes to
    file descriptor 2 during the block (:data:`RAY_INIT_NOISE`: no log level applies to it); every other line is
    written to stderr afterwards, in order. Processes started in the block inherit the capture as their stderr only
    for what they write before it ends (Ray's own servers write to their log files)."""
    if not enabled:
        yield
        return
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as capture:
        os.dup2(capture.fileno(), 2)
        try:
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            capture.seek(0)
            sys.stderr.writelines(line for line in capture.read().decode("utf-8", "replace").splitlines(keepends=True)
                                  if not any(p in line for p in patterns))
            sys.stderr.flush()


def quiet_logs(verbose: bool) -> None:
    """Raise :data:`CHATTY_LOGGERS` to WARNING (verbose: leave them as they are)."""
    if verbose:
        return
    for name in CHATTY_LOGGERS:
        logging.getLogger(name).setLevel(logging.WARNING)


def format_duration(seconds: float | None) -> str:
    """``"—"`` (unknown), ``"42s"``, ``"3m05s"`` or ``"2h07m"``."""
    if seconds is None or not math.isfinite(seconds):
        return "—"
    seconds = max(0, round(seconds))
    if seconds < 60:
        return f"{seconds}s"
    if seconds < 3600:
        return f"{seconds // 60}m{seconds % 60:02d}s"
    return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m"


def estimate_eta(durations: Sequence[float], running_elapsed: Sequence[float], pending: int,
                 concurrency: int) -> float | None:
    """Seconds until every trial is done (None until a trial finished, 0 when nothing is left), with ``d`` the mean
    duration of the trials that finished in this run, ``e`` how long a running one has run and ``concurrency`` the
    most trials seen running at once (at least 1)::

        eta = (sum(max(0, d - e) for e in running_elapsed) + pending * d) / concurrency"""
    if not running_elapsed and pending == 0:
        return 0.0
    if not durations:
        return None
    mean = sum(durations) / len(durations)
    work = sum(max(0.0, mean - e) for e in running_elapsed) + pending * mean
    return work / max(1, concurrency)


@dataclass
class TrialLine:
    """One row of the board."""

    status: str = "PENDING"  # PENDING | RUNNING | RETRYING | DONE | FAILED
    step: int | None = None
    value: float | None = None
    best: float | None = None
    retries: int = 0
    started: float | None = None
    finished: float | None = None


@dataclass
class TrialBoard:
    """The live table of a sweep run (see the module docstring). ``clock`` is injectable for tests."""

    sweep: str
    metric: str
    mode: str
    trial_ids: Sequence[str] = ()
    total: int | None = None  # trials to run; default len(trial_ids)
    interval_s: float = 10.0
    stream: TextIO | None = None
    clock: Callable[[], float] = time.time
    rows: dict[str, TrialLine] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for trial_id in self.trial_ids:
            self.rows.setdefault(trial_id, TrialLine())
        self.total = len(self.rows) if self.total is None else max(self.total, len(self.rows))
        self.start = self.clock()
        self.max_running = 0
        self._drawn_lines = 0  # lines of the copy on screen (TTY)
        self._last_body: str | None = None
        self._last_statuses: dict[str, str] = {}
        self._last_print = -math.inf

    # ------------------------------------------------------------------------------------------- events
    def line(self, trial_id: str) -> TrialLine:
        return self.rows.setdefault(trial_id, TrialLine())

    def started(self, trial_id: str) -> None:
        row = self.line(trial_id)
        row.status = "RUNNING"
        if row.started is None:
            row.started = self.clock()
        self.max_running = max(self.max_running, sum(r.status == "RUNNING" for r in self.rows.values()))

    def result(self, trial_id: str, step: int | None, value: float | None) -> None:
        row = self.line(trial_id)
        if row.status in ("PENDING", "RETRYING"):
            self.started(trial_id)
        if step is not None:
            row.step = step
        if value is not None:
            row.value = value
            better = min if self.mode == "min" else max
            row.best = value if row.best is None else better(row.best, value)

    def finished(self, trial_id: str, status: str = "DONE") -> None:
        row = self.line(trial_id)
        row.status = status
        row.finished = self.clock()

    def retried(self, trial_id: str) -> None:
        row = self.line(trial_id)
        row.retries += 1
        row.status = "RETRYING"

    # ------------------------------------------------------------------------------------------- text
    def eta(self) -> float | None:
        now, rows = self.clock(), self.rows.values()
        durations = [r.finished - r.started for r in rows
                     if r.status == "DONE" and r.started is not None and r.finished is not None]
        running = [now - r.started for r in rows if r.status in ("RUNNING", "RETRYING") and r.started is not None]
        pending = sum(r.status == "PENDING" for r in rows) + max(0, (self.total or 0) - len(self.rows))  # + unlisted
        return estimate_eta(durations, running, pending, self.max_running)

    def header(self) -> str:
        counts = Counter(r.status for r in self.rows.values())
        done, failed, running = counts["DONE"], counts["FAILED"], counts["RUNNING"]
        pending = max(0, (self.total or 0) - done - failed - running)
        return (f"[{self.sweep}] {format_duration(self.clock() - self.start)} elapsed  {done}/{self.total} done"
                f"{f', {failed} failed' if failed else ''}, {running} running, {pending} pending  "
                f"ETA {format_duration(self.eta())}")

    def body(self) -> str:
        width = max([5, *map(len, self.rows)])
        lines = [f"  {'trial':<{width}}  {'status':<8}  {'step':>6}  {self.metric:>10}  {'best':>10}  retries"]
        for trial_id, r in sorted(self.rows.items()):
            value = "" if r.value is None else f"{r.value:.4f}"
            best = "" if r.best is None else f"{r.best:.4f}"
            step = "" if r.step is None else str(r.step)
            lines.append(f"  {trial_id:<{width}}  {r.status:<8}  {step:>6}  {value:>10}  {best:>10}  {r.retries}")
        return "\n".join(lines)

    # ------------------------------------------------------------------------------------------- output
    def refresh(self, *, force: bool = False, stream: TextIO | None = None) -> bool:
        """Show the table on ``stream`` (default: the board's stream, else stdout) if it is due (see the module
        docstring); True if something was written."""
        out = stream or self.stream or sys.stdout
        tty = bool(getattr(out, "isatty", None) and out.isatty())
        now = self.clock()
        body = self.body()
        statuses = {k: r.status for k, r in self.rows.items()}
        if tty:
            due = force or body != self._last_body or now - self._last_print >= TTY_REFRESH_S
        else:
            changed = body != self._last_body
            due = changed and (force or statuses != self._last_statuses or now - self._last_print >= self.interval_s)
        if not due:
            return False
        text = f"{self.header()}\n{body}"
        if tty and self._drawn_lines:
            text = ANSI_UP_AND_CLEAR.format(n=self._drawn_lines) + text
        out.write(text + "\n")
        out.flush()
        self._drawn_lines = body.count("\n") + 2  # the header and the body
        self._last_body, self._last_statuses, self._last_print = body, statuses, now
        return True

    def release(self) -> None:
        """Stop redrawing over what is on screen (something else is about to print)."""
        self._drawn_lines = 0


def __getattr__(name: str) -> type:
    # Tune pickles a sweep's callbacks by reference into its experiment (tuner.pkl, read again by Tuner.restore):
    # a sweep started before ProgressTable moved to orchestrate.tune_glue names it here, and must still resume.
    # Imported on first use, so that importing this module still loads no Ray.
    if name == "ProgressTable":
        from orchestrate.tune_glue import ProgressTable

        return ProgressTable
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
