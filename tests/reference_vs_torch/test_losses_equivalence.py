"""The torch functional layer against the NumPy oracle: values, gradients, gradcheck, edge cases."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from acfnet import functional as AF
from acfnet import reference as R
from acfnet.reference import torch_composed as C

D = 24


def make_inputs(
    seed: int, batch: int = 2, max_disp: int = D, h: int = 5, w: int = 6, dtype: torch.dtype = torch.float64
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Cost [B, D, H, W], gt [B, H, W] with every edge case, σ map [B, H, W]."""
    g = torch.Generator().manual_seed(seed)
    cost = (3 * torch.randn(batch, max_disp, h, w, generator=g)).to(dtype)
    gt = torch.rand(batch, h, w, generator=g, dtype=torch.float64) * (max_disp - 1)
    edge = [
        float("nan"),  # unknown
        float("inf"),  # unknown
        max_disp + 3.0,  # out of range
        -0.5,  # out of range
        0.0,  # border, integer
        max_disp - 1.0,  # border, integer
        max_disp - 0.5,  # above D − 1, below D: out of range (a `< D` test would count it)
        max_disp - 1e-6,  # just below D: out of range
        7.0,  # integer
        7.5,  # tie between two candidates
        0.25,  # sub-pixel near the border
    ]
    flat = gt.view(-1)  # edge cases first, random sub-pixel values after them
    flat[: min(len(edge), flat.numel() - 1)] = torch.tensor(edge[: flat.numel() - 1], dtype=torch.float64)
    sigma = (0.8 + 1.2 * torch.rand(batch, h, w, generator=g, dtype=torch.float64)).to(dtype)
    return cost, gt.to(dtype), sigma


def np_(t: torch.Tensor) -> np.ndarray:
    return t.detach().double().numpy()


@pytest.mark.parametrize("alpha", [0.0, 1.0, 5.0])
@pytest.mark.parametrize("sigma_kind", ["scalar", "map"])
def test_focal_loss_value_float64(alpha: float, sigma_kind: str) -> None:
    cost, gt, sigma_map = make_inputs(1)
    sigma = 1.2 if sigma_kind == "scalar" else sigma_map
    expected = R.stereo_focal_loss(np_(cost), np_(gt), 1.2 if sigma_kind == "scalar" else np_(sigma_map), alpha)
    for band in (10, 1 << 20):  # many bands and one band give the same value
        got = AF.stereo_focal_loss(cost, gt, sigma, alpha, band_elements=band).item()
        assert got == pytest.approx(expected, rel=1e-10)
    assert C.stereo_focal_loss_composed(cost, gt, sigma, alpha).item() == pytest.approx(expected, rel=1e-10)


@pytest.mark.parametrize("alpha", [0.0, 5.0])
def test_focal_loss_value_float32(alpha: float) -> None:
    cost, gt, sigma = make_inputs(2, dtype=torch.float32)
    expected = R.stereo_focal_loss(np_(cost), np_(gt), np_(sigma), alpha)
    got = AF.stereo_focal_loss(cost, gt, sigma, alpha)
    assert got.dtype == torch.float32
    assert got.item() == pytest.approx(expected, rel=1e-5)


def test_focal_loss_mask_excludes_pixels() -> None:
    cost, gt, sigma = make_inputs(3)
    mask = torch.rand(gt.shape, generator=torch.Generator().manual_seed(0)) > 0.4
    expected = R.stereo_focal_loss(np_(cost), np_(gt), np_(sigma), 5.0, mask=mask.numpy())
    assert AF.stereo_focal_loss(cost, gt, sigma, 5.0, mask=mask).item() == pytest.approx(expected, rel=1e-10)


def numeric_grad(fn, x: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """Central finite differences of a scalar NumPy function (the oracle)."""
    grad = np.zeros_like(x)
    it = np.nditer(x, flags=["multi_index"])
    for _ in it:
        i = it.multi_index
        old = x[i]
        x[i] = old + h
        up = fn(x)
        x[i] = old - h
        down = fn(x)
        x[i] = old
        grad[i] = (up - down) / (2 * h)
    return grad


def test_focal_loss_gradients_match_oracle_finite_differences() -> None:
    cost, gt, sigma = make_inputs(4, batch=1, max_disp=10, h=3, w=4)
    cost.requires_grad_(True)
    sigma.requires_grad_(True)
    loss = AF.stereo_focal_loss(cost, gt, sigma, 5.0, band_elements=7)
    g_cost, g_sigma = torch.autograd.grad(loss, (cost, sigma))
    c0, s0, gt0 = np_(cost).copy(), np_(sigma).copy(), np_(gt)
    fd_cost = numeric_grad(lambda c: R.stereo_focal_loss(c, gt0, s0, 5.0), c0)
    fd_sigma = numeric_grad(lambda s: R.stereo_focal_loss(c0, gt0, s, 5.0), s0)
    np.testing.assert_allclose(g_cost.numpy(), fd_cost, rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(g_sigma.numpy(), fd_sigma, rtol=1e-5, atol=1e-8)


def test_fused_and_composed_gradients_agree() -> None:
    cost, gt, sigma = make_inputs(5)
    for impl in (AF.stereo_focal_loss, C.stereo_focal_loss_composed):
        c = cost.clone().requires_grad_(True)
        s = sigma.clone().requires_grad_(True)
        impl(c, gt, s, 5.0).backward()
        if impl is AF.stereo_focal_loss:
            ref = (c.grad, s.grad)
        else:
            torch.testing.assert_close(c.grad, ref[0], rtol=1e-9, atol=1e-12)
            torch.testing.assert_close(s.grad, ref[1], rtol=1e-9, atol=1e-12)


def test_gradcheck_every_loss_float64() -> None:
    cost, gt, sigma = make_inputs(6, batch=1, max_disp=8, h=3, w=4)
    cost.requires_grad_(True)
    sigma.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda c, s: AF.stereo_focal_loss(c, gt, s, 5.0, band_elements=9), (cost, sigma))
    assert torch.autograd.gradcheck(lambda c, s: AF.stereo_focal_loss(c, gt, s, 0.0), (cost, sigma))
    assert torch.autograd.gradcheck(lambda c, s: C.stereo_focal_loss_composed(c, gt, s, 5.0), (cost, sigma))
    disp = (torch.rand(gt.shape, dtype=torch.float64) * 8).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda d: AF.smooth_l1_loss(d, gt, 8), (disp,))
    logit = torch.randn(gt.shape, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: AF.confidence_loss(x, gt, 8), (logit,))
    assert torch.autograd.gradcheck(AF.soft_argmin, (cost,))
    assert torch.autograd.gradcheck(lambda s: AF.unimodal_labels(gt, s, 8), (sigma,))

    def adaptive(c: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return C.output_loss(c, gt, variant="adaptive", alpha=5.0, confidence_logit=x)["total"]

    assert torch.autograd.gradcheck(adaptive, (cost, logit))


def test_smooth_l1_confidence_soft_argmin_labels_match_oracle() -> None:
    cost, gt, sigma = make_inputs(7)
    disp = torch.rand(gt.shape, dtype=torch.float64) * D
    logit = 3 * torch.randn(gt.shape, dtype=torch.float64)
    assert AF.smooth_l1_loss(disp, gt, D).item() == pytest.approx(R.smooth_l1_loss(np_(disp), np_(gt), D), rel=1e-10)
    assert AF.confidence_loss(logit, gt, D).item() == pytest.approx(
        R.confidence_loss(np_(logit), np_(gt), D), rel=1e-10
    )
    np.testing.assert_allclose(np_(AF.soft_argmin(cost)), R.soft_argmin(np_(cost)), rtol=1e-10)
    np.testing.assert_allclose(np_(AF.unimodal_labels(gt, sigma, D)), R.unimodal_labels(np_(gt), np_(sigma), D),
                               rtol=1e-10, atol=1e-300)
    np.testing.assert_array_equal(AF.valid_mask(gt, D).numpy(), R.valid_mask(np_(gt), D))
    f = torch.rand(gt.shape, dtype=torch.float64)
    np.testing.assert_allclose(np_(AF.adaptive_sigma(f, 2.0, 1.0)), R.adaptive_sigma(np_(f), 2.0, 1.0), rtol=1e-12)


@pytest.mark.parametrize("variant", ["baseline", "uniform", "adaptive"])
def test_output_and_multi_level_loss_match_oracle(variant: str) -> None:
    outs_t, outs_n = [], []
    _, gt, _ = make_inputs(8)
    for seed in range(3):
        cost, _, _ = make_inputs(20 + seed)
        logit = torch.randn(gt.shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
        outs_t.append({"cost": cost, "confidence_logit": logit})
        outs_n.append({"cost": np_(cost), "confidence_logit": np_(logit)})
    kw = dict(variant=variant, alpha=5.0, sigma=1.2, s=1.0, eps=1.0, lambda_reg=0.1, lambda_conf=8.0)
    for o_t, o_n in zip(outs_t, outs_n):
        t = C.output_loss(o_t["cost"], gt, confidence_logit=o_t["confidence_logit"], **kw)
        n = R.output_loss(o_n["cost"], np_(gt), confidence_logit=o_n["confidence_logit"], **kw)
        assert set(t) == set(n)
        for key in n:
            assert t[key].item() == pytest.approx(n[key], rel=1e-10)
    weights = (0.5, 0.7, 1.0)
    total_t = C.multi_level_loss(outs_t, gt, weights, **kw).item()
    total_n = R.multi_level_loss(outs_n, np_(gt), weights, **kw)
    assert total_t == pytest.approx(total_n, rel=1e-10)


def test_multi_level_loss_is_the_weighted_sum_of_the_output_losses() -> None:
    """The oracle's level sum and the composed torch one each equal the weighted sum written out."""
    _, gt, _ = make_inputs(8)
    outputs = []
    for seed in range(3):
        cost, _, _ = make_inputs(30 + seed)
        logit = torch.randn(gt.shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
        outputs.append({"cost": cost, "confidence_logit": logit, "disp": AF.soft_argmin(cost) + 0.5 * seed})
    kw = dict(variant="adaptive", alpha=2.0)
    weights = (0.2, 0.7, 1.5)
    numpy_outputs = [{key: np_(value) for key, value in out.items()} for out in outputs]
    expected = sum(w * R.output_loss(o["cost"], np_(gt), confidence_logit=o["confidence_logit"], disp=o["disp"],
                                     **kw)["total"] for w, o in zip(weights, numpy_outputs))
    assert R.multi_level_loss(numpy_outputs, np_(gt), weights, **kw) == pytest.approx(expected, rel=1e-12)
    total = C.multi_level_loss(outputs, gt, weights, **kw)
    assert isinstance(total, torch.Tensor) and total.item() == pytest.approx(expected, rel=1e-10)
    with pytest.raises(ValueError, match="3 outputs but 2 level weights"):
        C.multi_level_loss(outputs, gt, weights[:2], **kw)


def test_no_valid_pixel_gives_zero_loss_and_zero_gradients() -> None:
    cost, _, sigma = make_inputs(9, dtype=torch.float32)
    gt = torch.full(sigma.shape, float("nan"))
    gt[0, 0, 0] = 1e6  # out of range is invalid too
    cost.requires_grad_(True)
    logit = torch.randn(gt.shape, requires_grad=True)
    total = C.output_loss(cost, gt, variant="adaptive", alpha=5.0, confidence_logit=logit)["total"]
    total = total + C.stereo_focal_loss_composed(cost, gt, 1.2, 5.0)
    total.backward()
    assert total.item() == 0.0
    assert torch.count_nonzero(cost.grad) == 0 and torch.count_nonzero(logit.grad) == 0
    assert torch.isfinite(cost.grad).all() and torch.isfinite(logit.grad).all()
    assert R.stereo_focal_loss(np_(cost), np_(gt), 1.2, 5.0) == 0.0


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_low_precision_inputs_are_computed_in_float32(dtype: torch.dtype) -> None:
    cost, gt, sigma = make_inputs(10, dtype=torch.float32)
    low = cost.to(dtype).requires_grad_(True)
    loss = AF.stereo_focal_loss(low, gt, sigma, 5.0)
    assert loss.dtype == torch.float32
    expected = R.stereo_focal_loss(np_(low), np_(gt), np_(sigma), 5.0)  # same (rounded) inputs
    assert loss.item() == pytest.approx(expected, rel=1e-5)
    loss.backward()
    assert low.grad is not None and low.grad.dtype == dtype and torch.isfinite(low.grad.float()).all()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        disp = AF.soft_argmin(low)
    assert disp.dtype == torch.float32
    np.testing.assert_allclose(disp.detach().numpy(), R.soft_argmin(np_(low)), rtol=1e-5, atol=1e-4)


def test_sharp_peak_does_not_cancel_in_float32() -> None:
    """With σ small the label peak is 1 − 1e-9: the naive 1 − P in float32 is 0; ours is exact."""
    max_disp = 16
    gt = torch.tensor([[[0.0]]])
    cost = torch.randn(1, max_disp, 1, 1)
    sigma = 0.05
    alpha = 1.0
    expected = R.stereo_focal_loss(np_(cost), np_(gt), sigma, alpha)
    assert AF.stereo_focal_loss(cost, gt, sigma, alpha).item() == pytest.approx(expected, rel=1e-5)
