"""Fuzz the config and sweep loaders: a mutated shipped file gives a valid object or a ConfigError, nothing else.

The default run is bounded (``ACFNET_FUZZ_CASES``, default 600 cases: about 10 s on one core). Large runs:
``ACFNET_FUZZ_CASES=100000 pytest tests/test_fuzz_yaml_loaders.py`` or ``python -m tests.fuzz_yaml_inputs
--cases 100000`` (docs/testing.md, "Fuzzing configs and sweep files").
"""

from __future__ import annotations

import os
import random

from tests.fuzz_yaml_inputs import BOMB, CONFIG_FILES, SWEEP_FILES, mutate, run_fuzz

CASES = int(os.environ.get("ACFNET_FUZZ_CASES", "600"))
SEED = int(os.environ.get("ACFNET_FUZZ_SEED", "0"))


def test_mutated_configs_and_sweeps_give_an_object_or_a_config_error():
    report = run_fuzz(CASES, SEED)
    details = "\n\n".join(f"{name}:\n{text[:2000]}\n{trace}" for name, text, trace in report.failures)
    assert report.failed == 0, f"{dict(report.outcomes)}\n{details}"
    assert report.cases == CASES
    # Both kinds of input and both outcomes were exercised (a fuzzer that only breaks files proves little).
    for kind in ("config", "sweep"):
        assert report.outcomes[f"{kind}: valid"] > 0, dict(report.outcomes)
        assert report.outcomes[f"{kind}: ConfigError"] > 0, dict(report.outcomes)


def test_the_mutator_is_seeded_and_changes_the_files():
    source = CONFIG_FILES[0].read_text(encoding="utf-8")
    first = [mutate(source, random.Random(i), sweep=False) for i in range(20)]
    again = [mutate(source, random.Random(i), sweep=False) for i in range(20)]
    assert first == again  # a failure is reproducible from its case number
    assert sum(text != source for text in first) >= 18
    assert CONFIG_FILES and SWEEP_FILES and BOMB.count("*a") == 8 * 9
