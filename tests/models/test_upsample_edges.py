"""Edges of the upsamplers that the exactness tests do not reach (kept alive by mutation testing):
the rows a transposed-conv band reads, the weight gradient with a frozen input, and the layout checks."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

from acfnet.models.heads import TransposedConvUpsample, _transposed_conv_rows
from acfnet.models.upsample import FastDeconvUpsample, TrilinearUpsample


@settings(max_examples=60, deadline=None)
@given(kernel=st.integers(1, 8), stride=st.integers(1, 4), padding=st.integers(0, 3), in_rows=st.integers(1, 9),
       data=st.data())
def test_transposed_conv_rows_are_exactly_the_contributing_rows(kernel, stride, padding, in_rows, data) -> None:
    """``[lo, hi)`` is the tightest range of input rows ``i`` with ``0 ≤ y + p − s·i ≤ k − 1`` for some output
    row ``y`` of the band (clipped to the input): a wider range gives the same values but does needless work."""
    padding = min(padding, kernel - 1)
    out_rows = (in_rows - 1) * stride - 2 * padding + kernel
    if out_rows < 1:
        return
    start = data.draw(st.integers(0, out_rows - 1))
    stop = data.draw(st.integers(start + 1, out_rows))
    rows = {i for y in range(start, stop) for i in range(in_rows) if 0 <= y + padding - stride * i <= kernel - 1}
    if not rows:  # stride > kernel leaves output rows that no input reaches; a band of only those is moot
        return
    lo, hi = _transposed_conv_rows(start, stop, kernel, stride, padding, in_rows)
    assert (lo, hi) == (min(rows), max(rows) + 1)


def test_transposed_conv_upsample_rows_refuse_an_empty_band() -> None:
    up = TransposedConvUpsample(2)
    x = torch.randn(1, 2, 2, 3, 4)
    assert up.upsample_rows(x, 0, 1).shape[-2] == 1
    for start, stop in ((2, 2), (3, 2), (-1, 2), (0, 7)):
        with pytest.raises(ValueError, match="start < stop"):
            up.upsample_rows(x, start, stop)


def test_weight_gradient_with_an_input_that_needs_none() -> None:
    """A cost volume that does not require grad (frozen trunk) still gives the upsampler's weight its gradient."""
    torch.manual_seed(0)
    module = FastDeconvUpsample().double()
    with torch.no_grad():
        module.weight.normal_()
    x = torch.randn(1, 1, 3, 4, 5, dtype=torch.float64)       # requires_grad False
    grad = torch.randn(1, 1, 12, 16, 20, dtype=torch.float64)
    module(x).backward(grad)
    weight = module.weight.detach().clone().requires_grad_()
    F.conv_transpose3d(x, weight, stride=4, padding=2).backward(grad)
    assert module.weight.grad is not None
    torch.testing.assert_close(module.weight.grad, weight.grad)


@pytest.mark.parametrize("bad", [torch.randn(1, 2, 2, 2, 2), torch.randn(1, 2, 2, 2)])
def test_trilinear_refuses_a_volume_with_channels_or_without_depth(bad: torch.Tensor) -> None:
    with pytest.raises(ValueError, match=r"\[B, 1, d, h, w\]"):
        TrilinearUpsample(True)(bad)
    with pytest.raises(ValueError, match=r"\[B, 1, d, h, w\]"):
        TrilinearUpsample(True).output_size(bad)


@pytest.mark.parametrize("size", [(0, 8, 8), (8, 0, 8), (8, 8, 0), (8, 8)])
def test_trilinear_refuses_an_output_size_that_is_not_three_positive_ints(size: tuple[int, ...]) -> None:
    """A zero extent would give an empty cost volume (a soft argmin over nothing), so it is refused up front."""
    with pytest.raises(ValueError, match="positive ints"):
        TrilinearUpsample(True).output_size(torch.randn(1, 1, 2, 2, 2), size)


def test_trilinear_upsample_rows_refuse_an_empty_band() -> None:
    up = TrilinearUpsample(True)
    x = torch.randn(1, 1, 2, 3, 4)
    assert up.upsample_rows(x, 2, 3).shape[-2] == 1
    for start, stop in ((2, 2), (3, 2), (-1, 2), (0, 13)):
        with pytest.raises(ValueError, match="start < stop"):
            up.upsample_rows(x, start, stop)


def test_bilinear_kernel_has_the_documented_taps_and_sums_to_one_per_phase() -> None:
    """k = 8, stride 4: taps 1/8, 3/8, 5/8, 7/8, 7/8, 5/8, 3/8, 1/8; the two taps of each output phase sum to 1,
    so a constant volume stays constant away from the border."""
    from acfnet.models.heads import bilinear_kernel_

    weight = bilinear_kernel_(torch.empty(1, 1, 8, 8, 8, dtype=torch.float64), stride=4)
    taps = torch.tensor([1, 3, 5, 7, 7, 5, 3, 1], dtype=torch.float64) / 8
    torch.testing.assert_close(weight[0, 0], taps[:, None, None] * taps[None, :, None] * taps[None, None, :])
    out = F.conv_transpose3d(torch.ones(1, 1, 4, 4, 4, dtype=torch.float64), weight, stride=4, padding=2)
    torch.testing.assert_close(out[..., 2:-2, 2:-2, 2:-2], torch.ones_like(out[..., 2:-2, 2:-2, 2:-2]))


@pytest.mark.parametrize("stride", [2, 4])
def test_transposed_conv_output_size_accepts_exactly_the_reachable_sizes(stride: int) -> None:
    """A stride-s upsampling of ``low`` rows gives between ``s·low − s + 1`` and ``s·low`` rows, no fewer."""
    up = TransposedConvUpsample(1, kernel=3, stride=stride, padding=1)
    x = torch.zeros(1, 1, 3, 3, 3)
    for high in range(stride * 3 - stride + 1, stride * 3 + 1):
        assert up.output_size(x, (high, high, high)) == (high, high, high)
    for high in (stride * 3 - stride, stride * 3 + 1):
        with pytest.raises(ValueError, match="cannot give"):
            up.output_size(x, (high, 3 * stride, 3 * stride))
