"""Ray Tune pieces of the driver: the live progress table and the Ctrl+C stopper (imports Ray).

They are module-level classes so that Tune pickles them by reference; the state they share with the driver
(the interrupt flag, the output stream) lives in module globals, not in the pickled objects.
"""

from __future__ import annotations

import sys
import threading
import time
from typing import Any

from ray import tune

#: Set by the driver's SIGINT handler; the stopper then ends every trial.
INTERRUPTED = threading.Event()
#: Where the progress table is printed (the driver sets it; default stdout).
OUTPUT: dict[str, Any] = {"stream": None}


class StopOnInterrupt(tune.Stopper):
    """Stops every trial once Ctrl+C set :data:`INTERRUPTED` (Tune's own SIGINT handler is disabled)."""

    def __call__(self, trial_id: str, result: dict) -> bool:
        return INTERRUPTED.is_set()

    def stop_all(self) -> bool:
        return INTERRUPTED.is_set()


class ProgressTable(tune.Callback):
    """A concise live table: trial, status, step, latest and best metric, retries (printed at most every
    ``interval_s`` seconds, and at every trial completion / failure / retry)."""

    def __init__(self, sweep: str, metric: str, mode: str, total: int, interval_s: float) -> None:
        self.sweep, self.metric, self.mode, self.total, self.interval_s = sweep, metric, mode, total, interval_s
        self.rows: dict[str, dict[str, Any]] = {}
        self.last_print = 0.0
        self.start = time.time()

    def _row(self, trial: Any) -> dict[str, Any]:
        trial_id = trial.config["trial"]["trial_id"]
        return self.rows.setdefault(trial_id, {"status": "PENDING", "step": "", "value": None, "best": None,
                                               "retries": 0})

    def on_trial_start(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
        self._row(trial)["status"] = "RUNNING"
        self._print()

    def on_trial_result(self, iteration: int, trials: list, trial: Any, result: dict, **info: Any) -> None:
        row = self._row(trial)
        row["status"] = "RUNNING"
        row["step"] = int(result.get("step", 0))
        if self.metric in result:
            value = float(result[self.metric])
            row["value"] = value
            better = min if self.mode == "min" else max
            row["best"] = value if row["best"] is None else better(row["best"], value)
        self._print()

    def on_trial_complete(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
        self._row(trial)["status"] = "DONE"
        self._print(force=True)

    def on_trial_recover(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
        row = self._row(trial)
        row["retries"] += 1
        row["status"] = "RETRYING"
        self._print(force=True)

    def on_trial_error(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
        self._row(trial)["status"] = "FAILED"
        self._print(force=True)

    def table(self) -> str:
        done = sum(r["status"] == "DONE" for r in self.rows.values())
        width = max([5, *map(len, self.rows)])
        lines = [f"[{self.sweep}] {time.time() - self.start:7.1f}s  {done}/{self.total} trials done",
                 f"  {'trial':<{width}}  {'status':<8}  {'step':>6}  {self.metric:>10}  {'best':>10}  retries"]
        for trial_id, r in sorted(self.rows.items()):
            value = "" if r["value"] is None else f"{r['value']:.4f}"
            best = "" if r["best"] is None else f"{r['best']:.4f}"
            lines.append(f"  {trial_id:<{width}}  {r['status']:<8}  {r['step']!s:>6}  {value:>10}  {best:>10}  "
                         f"{r['retries']}")
        return "\n".join(lines)

    def _print(self, force: bool = False) -> None:
        now = time.time()
        if not force and now - self.last_print < self.interval_s:
            return
        self.last_print = now
        print(self.table(), file=OUTPUT["stream"] or sys.stdout, flush=True)
