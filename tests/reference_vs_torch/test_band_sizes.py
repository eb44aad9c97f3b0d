"""The banded soft argmin and fused loss: bands of the documented size, and empty inputs."""

from __future__ import annotations

import pytest
import torch

import acfnet.functional.disparity as disparity
from acfnet import functional as AF
from acfnet.objective.output import fused_output_loss


def test_soft_argmin_bands_hold_band_elements(monkeypatch: pytest.MonkeyPatch) -> None:
    """Without autograd each band is ``band_elements // (B·D·W)`` rows: the memory bound of inference."""
    batch, max_disp, height, width = 2, 8, 7, 5
    cost = torch.randn(batch, max_disp, height, width)
    rows_seen: list[int] = []
    original = disparity.band_softmax

    def spy(band: torch.Tensor) -> disparity.BandSoftmax:
        rows_seen.append(band.shape[2])
        return original(band)

    monkeypatch.setattr(disparity, "band_softmax", spy)
    out = AF.soft_argmin(cost, band_elements=2 * batch * max_disp * width)
    assert rows_seen == [2, 2, 2, 1]
    torch.testing.assert_close(out, (torch.softmax(-cost, 1) * torch.arange(8.0).view(1, 8, 1, 1)).sum(1))


@pytest.mark.parametrize("shape", [(0, 8, 3, 4), (1, 8, 3, 0)])
def test_empty_inputs_give_empty_disparities_and_a_zero_loss(shape: tuple[int, ...]) -> None:
    cost = torch.randn(*shape, dtype=torch.float64, requires_grad=True)
    gt = torch.rand(shape[0], shape[2], shape[3], dtype=torch.float64) * 7
    assert AF.soft_argmin(cost.detach()).shape == gt.shape
    loss, terms, disp = fused_output_loss(cost, gt, variant="uniform", alpha=1.0)
    assert disp.shape == gt.shape and float(loss.detach()) == 0.0 and float(terms["total"]) == 0.0
    loss.backward()
    assert cost.grad is not None and cost.grad.shape == cost.shape


@pytest.mark.parametrize("band_elements", [1, 2 * 8 * 3, 10**9])
def test_banded_focal_loss_covers_every_row_of_a_tall_image(band_elements: int) -> None:
    """Bands run over the rows (H), also when H > W: a loop bounded by W would skip rows of a tall image."""
    from acfnet import reference

    gen = torch.Generator().manual_seed(5)
    cost = torch.randn(2, 8, 9, 3, dtype=torch.float64, generator=gen, requires_grad=True)
    gt = torch.rand(2, 9, 3, dtype=torch.float64, generator=gen) * 7
    sigma = 0.5 + torch.rand(2, 9, 3, dtype=torch.float64, generator=gen)
    loss = AF.stereo_focal_loss(cost, gt, sigma, 2.0, band_elements=band_elements)
    expected = reference.stereo_focal_loss(cost.detach().numpy(), gt.numpy(), sigma.numpy(), 2.0)
    assert float(loss.detach()) == pytest.approx(float(expected), rel=1e-10)
    loss.backward()
    assert cost.grad is not None and bool((cost.grad[:, :, 3:].abs().sum((0, 1, 3)) > 0).all())  # rows past W too
