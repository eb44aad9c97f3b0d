"""The model's σ map against Eq. 5, ``σ = s·(1 − sigmoid(logit)) + ε``, with ``s ≠ 1`` and ``ε ≠ 1``.

A range check with ``s = ε = 1`` cannot tell ``s·(1 − f) + ε`` from ``s·f + ε`` (both lie in ``[1, 2]``), and
the loss recomputes σ from the logit, so only a value check catches an inverted σ (evaluation's σ maps,
sparsification by σ and ``predict``'s ``sigma.png`` would all be upside down). The expected value is
computed here, in float64, from the returned logit — not with the code under test.
"""

from __future__ import annotations

import pytest
import torch

from acfnet.models.stereo import build_model
from acfnet.objective.sigma import sigma_from_logit

from .helpers import BACKBONES, stereo_pair, tiny_config

S, EPS = 3.0, 0.25


def eq5(logit: torch.Tensor, s: float = S, eps: float = EPS) -> torch.Tensor:
    """Eq. 5 written out in float64: ``s·(1 − 1/(1 + e^(−logit))) + ε``."""
    confidence = 1.0 / (1.0 + torch.exp(-logit.detach().double()))
    return s * (1.0 - confidence) + eps


def assert_eq5(out: dict[str, torch.Tensor]) -> None:
    logit, sigma = out["confidence_logit"], out["sigma"]
    assert sigma.shape == logit.shape and sigma.dtype == torch.float32
    assert float(logit.detach().std()) > 0.01, "the logits are all equal: the check would not see an inversion"
    torch.testing.assert_close(sigma.detach().double(), eq5(logit), rtol=1e-6, atol=1e-6)
    # Orientation, independently of the formula: the most confident pixel has the smallest σ.
    flat_logit, flat_sigma = logit.detach().flatten(), sigma.detach().flatten()
    assert flat_sigma[flat_logit.argmax()] == flat_sigma.min()
    assert flat_sigma[flat_logit.argmin()] == flat_sigma.max()


def test_sigma_from_logit_hand_values() -> None:
    """logit 0 → f = ½ → σ = s/2 + ε; a confident pixel → ε; an unconfident one → s + ε."""
    logit = torch.tensor([[[0.0, 40.0, -40.0, 2.0]]])
    sigma = sigma_from_logit(logit, S, EPS)
    expected = torch.tensor([[[S / 2 + EPS, EPS, S + EPS, S / (1 + torch.e**2) + EPS]]])
    torch.testing.assert_close(sigma, expected.float(), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("backbone", BACKBONES)
def test_model_sigma_is_eq5_of_its_logit_in_training_and_eval(backbone: str) -> None:
    model = build_model(tiny_config(backbone=backbone, variant="adaptive"), s=S, eps=EPS)
    left, right, _ = stereo_pair()
    outputs = model(left, right)
    for out in outputs:
        assert_eq5(out)
    model.eval()
    with torch.no_grad():
        assert_eq5(model(left, right)[0])


@pytest.mark.parametrize("backbone", BACKBONES)
def test_row_banded_sigma_is_eq5_of_its_logit(backbone: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """The eval-mode banded head (``inference_chunk_rows`` < H) computes σ per band: same Eq. 5."""
    model = build_model(tiny_config(backbone=backbone, variant="adaptive", inference_chunk_rows=8),
                        s=S, eps=EPS).eval()
    bands: list[int] = []
    chunked = model._head_chunked

    def spy(*args: object, **kwargs: object) -> object:
        bands.append(1)
        return chunked(*args, **kwargs)

    monkeypatch.setattr(model, "_head_chunked", spy)
    left, right, _ = stereo_pair()
    with torch.no_grad():
        out = model(left, right)[0]
    assert bands, "the banded path did not run"
    assert_eq5(out)


def test_sigma_follows_the_model_s_and_eps() -> None:
    """Two models with the same weights and different (s, ε) give σ maps related by Eq. 5."""
    cfg = tiny_config(variant="adaptive")
    torch.manual_seed(1)
    a = build_model(cfg, s=1.0, eps=1.0).eval()
    b = build_model(cfg, s=S, eps=EPS).eval()
    b.load_state_dict(a.state_dict())
    left, right, _ = stereo_pair()
    with torch.no_grad():
        sigma_a, sigma_b = a(left, right)[0]["sigma"].double(), b(left, right)[0]["sigma"].double()
    # σ_a = (1 − f) + 1 → 1 − f = σ_a − 1; σ_b = S·(1 − f) + EPS.
    torch.testing.assert_close(sigma_b, S * (sigma_a - 1.0) + EPS, rtol=1e-5, atol=1e-5)
