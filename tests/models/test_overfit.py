"""A tiny model overfits one synthetic stereo pair: the loss falls at least 10× within 30 steps.

The baseline variant is used because its loss (smooth L1) can approach 0; the stereo focal loss of the
uniform / adaptive variants is bounded below by the (weighted) entropy of the unimodal labels, so a 10× fall
is not a property of a correct implementation there.
"""

from __future__ import annotations

import numpy as np
import torch

from acfnet.models.stereo import build_model
from acfnet.objective import AcfLoss, LossConfig

from .helpers import tiny_config


def _synthetic_pair() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    from acfnet.data.synthetic import generate_stereo_sample

    sample = generate_stereo_sample(0, seed=3, height=32, width=64, max_disp=16, min_shapes=1, max_shapes=2)

    def image(array: np.ndarray) -> torch.Tensor:
        x = torch.from_numpy(array).permute(2, 0, 1).float().div(255.0)
        return ((x - x.mean()) / x.std().clamp(min=1e-3)).unsqueeze(0)

    return image(sample.left), image(sample.right), torch.from_numpy(sample.disp).unsqueeze(0)


def test_tiny_model_overfits_one_pair() -> None:
    torch.manual_seed(0)
    cfg = tiny_config(variant="baseline", feature_channels=8, agg_channels=8)
    model = build_model(cfg)
    loss_fn = AcfLoss(LossConfig(), cfg)
    left, right, gt = _synthetic_pair()
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(30):
        optimizer.zero_grad(set_to_none=True)
        total, _ = loss_fn(model(left, right), gt)
        total.backward()
        optimizer.step()
        losses.append(float(total.detach()))
        if losses[-1] <= losses[0] / 10:
            break
    assert np.isfinite(losses).all()
    assert min(losses) <= losses[0] / 10, f"loss went {losses[0]:.3f} → {min(losses):.3f} in {len(losses)} steps"
