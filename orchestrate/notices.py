"""One-line notices the sweep command prints besides its tables: missing data in a dry run, kept trials on a re-run."""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence

from orchestrate.spec import MISSING_DATA_FIX, ResolvedTrial, SweepSpec


def missing_data_warning(spec: SweepSpec, resolved: Sequence[ResolvedTrial]) -> str | None:
    """``--dry-run``'s warning when trials' dataset folders are missing (the real run refuses them), else None."""
    problems = Counter(trial.missing_data for trial in resolved if trial.missing_data)
    if not problems:
        return None
    lines = [f"warning: {problem} for {count} of {len(resolved)} trial(s)" for problem, count in problems.items()]
    return "\n".join([*lines, f"  {MISSING_DATA_FIX}; the real run ({spec.source}) refuses to start until then."])


def kept_trials_notice(count: int) -> str | None:
    """What a re-run of a sweep says about the trials an earlier run finished (None when there are none)."""
    if count < 1:
        return None
    return f"{count} trial{'s' if count != 1 else ''} finished earlier, kept; --fresh to start over"
