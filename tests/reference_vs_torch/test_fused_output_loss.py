"""``fused_output_loss`` (soft argmin + smooth L1 + stereo focal in one banded pass) against the oracle and
against the composed ``output_loss``: values, every gradient, bands, weights, precisions, edge cases."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from acfnet import functional as AF
from acfnet import reference as R
from acfnet.functional.disparity import EXP_FLOOR
from acfnet.objective.output import fused_output_loss
from acfnet.reference import torch_composed as C
from tests.reference_vs_torch.test_losses_equivalence import D, make_inputs, np_

VARIANTS = ("baseline", "uniform", "adaptive")
HYPER = dict(alpha=5.0, sigma=1.2, s=1.0, eps=1.0, lambda_reg=0.1, lambda_conf=8.0)


def _logit(shape: torch.Size, seed: int, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    return (2 * torch.randn(shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)).to(dtype)


def _fused_and_grads(cost, gt, logit, variant, weight=1.0, band=1 << 18, mask=None, scale=None):
    c = cost.clone().requires_grad_(True)
    x = logit.clone().requires_grad_(True)
    weighted, terms, disp = fused_output_loss(
        c, gt, variant=variant, confidence_logit=x, weight=weight, band_elements=band, mask=mask, **HYPER)
    (weighted if scale is None else weighted * scale).backward()
    return weighted.detach(), terms, disp, c.grad, x.grad


def _composed_and_grads(cost, gt, logit, variant, weight=1.0, mask=None, scale=None):
    c = cost.clone().requires_grad_(True)
    x = logit.clone().requires_grad_(True)
    terms = C.output_loss(c, gt, variant=variant, confidence_logit=x, mask=mask, **HYPER)
    total = weight * terms["total"]
    (total if scale is None else total * scale).backward()
    return total.detach(), terms, AF.soft_argmin(cost), c.grad, x.grad


@pytest.mark.parametrize("variant", VARIANTS)
def test_terms_and_disparity_equal_the_oracle_float64(variant: str) -> None:
    cost, gt, _ = make_inputs(31)
    logit = _logit(gt.shape, 1)
    expected = R.output_loss(np_(cost), np_(gt), variant=variant, confidence_logit=np_(logit), **HYPER)
    for band in (1, 37, 1 << 20):  # one element (→ one row) per band, bands not aligned to rows, one band
        weighted, terms, disp, _, _ = _fused_and_grads(cost, gt, logit, variant, weight=0.7, band=band)
        assert set(terms) == set(expected)
        for key, value in expected.items():
            assert terms[key].item() == pytest.approx(value, rel=1e-10), key
        assert weighted.item() == pytest.approx(0.7 * expected["total"], rel=1e-10)
        np.testing.assert_allclose(np_(disp), R.soft_argmin(np_(cost)), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("scale", [None, 2.5])
def test_gradients_equal_the_composed_loss_float64(variant: str, scale: float | None) -> None:
    """Closed-form gradients (cost, and through σ and Eq. 8 the logit) = autograd through the composed ops,
    with the level weight folded in and with an incoming gradient ≠ 1 (e.g. a GradScaler)."""
    cost, gt, _ = make_inputs(32)
    logit = _logit(gt.shape, 2)
    mask = torch.rand(gt.shape, generator=torch.Generator().manual_seed(3)) > 0.2
    fused = _fused_and_grads(cost, gt, logit, variant, weight=0.7, band=50, mask=mask, scale=scale)
    composed = _composed_and_grads(cost, gt, logit, variant, weight=0.7, mask=mask, scale=scale)
    torch.testing.assert_close(fused[0], composed[0], rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(fused[3], composed[3], rtol=1e-9, atol=1e-12)
    if variant == "adaptive":
        torch.testing.assert_close(fused[4], composed[4], rtol=1e-9, atol=1e-12)
    else:
        assert fused[4] is None and composed[4] is None  # the logit is not used


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("dtype", [torch.float64, torch.bfloat16])
def test_channels_last_cost_gives_the_same_loss_and_a_gradient_in_its_layout(variant: str,
                                                                             dtype: torch.dtype) -> None:
    """The learned upsampler writes a channels_last cost (D innermost): same values and gradients as the
    contiguous cost, and the cost gradient keeps the channels_last layout (no copy back in backward)."""
    cost, gt, _ = make_inputs(33)
    cost = cost.to(dtype)
    logit = _logit(gt.shape, 3)
    cost_cl = cost.contiguous(memory_format=torch.channels_last)
    assert not cost_cl.is_contiguous()
    tol = 1e-12 if dtype == torch.float64 else 1e-6
    for band in (1, 1 << 20):
        flat = _fused_and_grads(cost, gt, logit, variant, weight=0.7, band=band)
        last = _fused_and_grads(cost_cl, gt, logit, variant, weight=0.7, band=band)
        assert last[3].is_contiguous(memory_format=torch.channels_last)
        assert last[0].item() == pytest.approx(flat[0].item(), rel=tol)
        torch.testing.assert_close(last[2], flat[2], rtol=tol, atol=tol)
        torch.testing.assert_close(last[3].double(), flat[3].double(), rtol=tol, atol=tol)
        if flat[4] is not None:
            torch.testing.assert_close(last[4], flat[4], rtol=tol, atol=tol)


def test_gradcheck_float64() -> None:
    cost, gt, _ = make_inputs(33, batch=1, max_disp=8, h=3, w=4)
    logit = _logit(gt.shape, 4).requires_grad_(True)
    cost.requires_grad_(True)
    for variant in VARIANTS:
        def f(c: torch.Tensor, x: torch.Tensor, variant: str = variant) -> torch.Tensor:
            return fused_output_loss(c, gt, variant=variant, confidence_logit=x, weight=0.5, band_elements=9,
                                       **HYPER)[0]
        assert torch.autograd.gradcheck(f, (cost, logit)), variant


@pytest.mark.parametrize("variant", VARIANTS)
def test_float32_equals_the_oracle(variant: str) -> None:
    cost, gt, _ = make_inputs(34, dtype=torch.float32)
    logit = _logit(gt.shape, 5, torch.float32)
    expected = R.output_loss(np_(cost), np_(gt), variant=variant, confidence_logit=np_(logit), **HYPER)
    _, terms, disp, g_cost, _ = _fused_and_grads(cost, gt, logit, variant)
    for key, value in expected.items():
        assert terms[key].item() == pytest.approx(value, rel=1e-5, abs=1e-6), key
    assert disp.dtype == torch.float32 and g_cost.dtype == torch.float32
    composed = _composed_and_grads(cost.double(), gt.double(), logit.double(), variant)
    scale = float(composed[3].abs().max())
    torch.testing.assert_close(g_cost.double(), composed[3], rtol=1e-4, atol=1e-5 * scale)


def test_exponent_floor_changes_nothing_at_float32_resolution() -> None:
    """Peaky costs (softmax terms down to e^-1000) and sharp labels (σ ≥ ε = 0.3 → label terms down to
    e^-80 at D = 24): the float32 result, computed with the exponent floor, equals the float64 oracle, which
    has no floor at all."""
    cost, gt, _ = make_inputs(35, dtype=torch.float32)
    cost = cost * 60  # min-to-max spread of several hundred
    logit = _logit(gt.shape, 6, torch.float32)
    hyper = dict(HYPER, s=0.3, eps=0.3)
    expected = R.output_loss(np_(cost), np_(gt), variant="adaptive", confidence_logit=np_(logit), **hyper)
    _, terms, disp = fused_output_loss(cost, gt, variant="adaptive", confidence_logit=logit, **hyper)
    for key, value in expected.items():
        assert terms[key].item() == pytest.approx(value, rel=1e-5, abs=1e-6), key
    np.testing.assert_allclose(disp.numpy(), R.soft_argmin(np_(cost)), rtol=1e-5, atol=1e-4)
    assert EXP_FLOOR[torch.float32] <= -40.0  # e^floor · D stays far below float32 resolution
    assert D * np.exp(EXP_FLOOR[torch.float32]) < 1e-3 * np.finfo(np.float32).eps


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_low_precision_cost_keeps_its_dtype_for_the_gradient(dtype: torch.dtype) -> None:
    cost, gt, _ = make_inputs(36, dtype=torch.float32)
    low = cost.to(dtype)
    logit = _logit(gt.shape, 7, torch.float32)
    expected = R.output_loss(np_(low), np_(gt), variant="adaptive", confidence_logit=np_(logit), **HYPER)
    weighted, terms, disp, g_low, _ = _fused_and_grads(low, gt, logit, "adaptive")
    assert weighted.dtype == torch.float32 and disp.dtype == torch.float32
    assert terms["total"].item() == pytest.approx(expected["total"], rel=1e-5)
    assert g_low.dtype == dtype
    g_ref = _composed_and_grads(low.float(), gt, logit, "adaptive")[3]
    torch.testing.assert_close(g_low.float(), g_ref, rtol=2e-2, atol=2e-2 * float(g_ref.abs().max()))


def test_no_valid_pixel_gives_zero_and_zero_gradients() -> None:
    cost, _, _ = make_inputs(37, dtype=torch.float32)
    gt = torch.full((cost.shape[0], *cost.shape[2:]), float("nan"))
    logit = _logit(gt.shape, 8, torch.float32)
    for variant in VARIANTS:
        weighted, terms, _, g_cost, g_logit = _fused_and_grads(cost, gt, logit, variant)
        assert weighted.item() == 0.0 and terms["total"].item() == 0.0
        assert torch.count_nonzero(g_cost) == 0
        assert g_logit is None or torch.count_nonzero(g_logit) == 0


def test_bad_arguments_are_refused() -> None:
    cost, gt, _ = make_inputs(38)
    with pytest.raises(ValueError, match="unknown variant"):
        fused_output_loss(cost, gt, variant="psmnet", alpha=5.0)
    with pytest.raises(ValueError, match="needs confidence_logit"):
        fused_output_loss(cost, gt, variant="adaptive", alpha=5.0)


@settings(max_examples=25, deadline=None)
@given(
    batch=st.integers(1, 2), max_disp=st.integers(2, 12), h=st.integers(1, 4), w=st.integers(1, 5),
    band=st.integers(1, 200), seed=st.integers(0, 2**16), variant=st.sampled_from(VARIANTS),
    alpha=st.sampled_from([0.0, 1.0, 5.0]),
)
def test_property_fused_equals_composed(batch, max_disp, h, w, band, seed, variant, alpha) -> None:
    """Any shape, band size, α and variant: same total and cost gradient as the composed Eq. 7."""
    cost, gt, _ = make_inputs(seed, batch=batch, max_disp=max_disp, h=h, w=w)
    logit = _logit(gt.shape, seed + 1)
    hyper = dict(HYPER, alpha=alpha)
    c1, c2 = cost.clone().requires_grad_(True), cost.clone().requires_grad_(True)
    fused, _, _ = fused_output_loss(c1, gt, variant=variant, confidence_logit=logit, band_elements=band, **hyper)
    composed = C.output_loss(c2, gt, variant=variant, confidence_logit=logit, **hyper)["total"]
    fused.backward()
    composed.backward()
    torch.testing.assert_close(fused, composed, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(c1.grad, c2.grad, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32, torch.bfloat16])
def test_banded_soft_argmin_without_grad_equals_the_autograd_form(dtype: torch.dtype) -> None:
    """Without autograd the soft argmin runs over bands (with the exponent floor); it equals the composed
    softmax form and the oracle, for peaky costs too, whatever the band size."""
    cost, _, _ = make_inputs(39, dtype=torch.float32)
    cost = (cost * 40).to(dtype)  # spreads of a few hundred: the floor applies
    expected = R.soft_argmin(np_(cost))
    with_grad = AF.soft_argmin(cost.clone().requires_grad_(True)).detach()
    tol = dict(rtol=1e-10, atol=1e-10) if dtype == torch.float64 else dict(rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(np_(with_grad), expected, **tol)
    for band in (1, 50, 1 << 20):
        with torch.no_grad():
            banded = AF.soft_argmin(cost, band_elements=band)
        assert banded.dtype == (torch.float64 if dtype == torch.float64 else torch.float32)
        np.testing.assert_allclose(np_(banded), expected, **tol)
