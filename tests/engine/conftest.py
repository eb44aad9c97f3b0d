"""Engine tests run torch on one thread: on a shared, oversubscribed CPU, OpenMP's spin-waiting makes
multi-threaded tiny convolutions 10-30x slower (measured: 20 tiny training steps 3.4 s on 1 thread, 106 s on
2 threads with other jobs on the 2 cores)."""

from __future__ import annotations

import pytest


@pytest.fixture(autouse=True)
def _one_torch_thread(one_torch_thread):
    """Every test here runs with one torch thread (tests/conftest.py)."""
