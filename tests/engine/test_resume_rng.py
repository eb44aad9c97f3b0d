"""Resume restores every global generator: Python, NumPy and torch match an uninterrupted run's, step by step.

Our own code draws nothing from the NumPy (or Python) global generator in the main process today, so a
resume that skipped one would still reproduce the losses; a user's code that draws from it (a hook, a
model, a loss) would drift. Here a hook draws from all three after every step and records the states.
"""

from __future__ import annotations

import random

import numpy as np
import torch

from acfnet.engine.hooks import HookBase

from .test_trainer_loop import StopAt, _cfg, _trainer


class DrawsFromEveryGenerator(HookBase):
    """After each step: draw from the Python, NumPy and torch global generators, then record their states."""

    def __init__(self) -> None:
        self.states: dict[int, tuple[object, object, torch.Tensor]] = {}

    def after_step(self, trainer: object, step: int, terms: object) -> None:
        random.random()
        np.random.rand()  # noqa: NPY002 (the legacy global generator is the point)
        torch.rand(1)
        self.states[step] = (random.getstate(), np.random.get_state(legacy=False),  # noqa: NPY002
                             torch.get_rng_state())


def _same(a: tuple[object, object, torch.Tensor], b: tuple[object, object, torch.Tensor]) -> dict[str, bool]:
    np_a, np_b = a[1], b[1]
    numpy_equal = (np_a["bit_generator"] == np_b["bit_generator"]  # type: ignore[index]
                   and np.array_equal(np_a["state"]["key"], np_b["state"]["key"])  # type: ignore[index]
                   and np_a["state"]["pos"] == np_b["state"]["pos"])  # type: ignore[index]
    return {"python": a[0] == b[0], "numpy": bool(numpy_equal), "torch": torch.equal(a[2], b[2])}


def test_resume_restores_python_numpy_and_torch_generators(tmp_path):
    cfg = _cfg(max_steps=10, checkpoint_every=3)
    reference = DrawsFromEveryGenerator()
    _trainer(cfg, tmp_path / "one", hooks=[reference]).run()

    first = DrawsFromEveryGenerator()
    _trainer(cfg, tmp_path / "two", hooks=[first, StopAt(6)]).run()
    assert sorted(first.states) == list(range(1, 7))
    resumed = DrawsFromEveryGenerator()
    result = _trainer(cfg, tmp_path / "two", hooks=[resumed]).run(resume=True)
    assert result.resumed_from is not None and result.resumed_from.name == "step-00000006.pt"
    assert sorted(resumed.states) == list(range(7, 11))

    for step in range(1, 11):
        got = (first.states if step <= 6 else resumed.states)[step]
        assert _same(got, reference.states[step]) == {"python": True, "numpy": True, "torch": True}, step
    # The comparison is not vacuous: the generators moved from step to step.
    assert _same(reference.states[7], reference.states[8]) == {"python": False, "numpy": False, "torch": False}


def test_loading_samples_leaves_the_callers_generators_alone(tmp_path):
    """Each sample is drawn with re-seeded generators, and the caller's states are put back afterwards.

    Nothing of ours draws from Python's or NumPy's global generator in the main process, so after step ``k``
    their states are exactly those of ``seed`` plus the hook's ``k`` draws. A restore that skipped NumPy
    would leave it at the last sample's seed instead (and hide the drift of the resume test above).
    """
    cfg = _cfg(max_steps=6)
    recorder = DrawsFromEveryGenerator()
    _trainer(cfg, tmp_path, hooks=[recorder]).run()
    python, numpy = random.Random(cfg.train.seed), np.random.RandomState(cfg.train.seed)
    for step in range(1, 7):
        python.random()
        numpy.rand()
        state = recorder.states[step]
        assert state[0] == python.getstate(), step
        expected = numpy.get_state(legacy=False)
        assert np.array_equal(state[1]["state"]["key"], expected["state"]["key"]), step  # type: ignore[index]
        assert state[1]["state"]["pos"] == expected["state"]["pos"], step  # type: ignore[index]
