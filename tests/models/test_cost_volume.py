"""The vectorised concatenation volume equals the official per-disparity loop, values and gradients."""

from __future__ import annotations

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from acfnet.models.cost_volume import concat_cost_volume, concat_cost_volume_loop


@settings(max_examples=25, deadline=None)
@given(batch=st.integers(1, 2), channels=st.integers(1, 3), height=st.integers(1, 4), width=st.integers(1, 9),
       num_disp=st.integers(1, 12), seed=st.integers(0, 2**16))
def test_vectorised_equals_loop(batch: int, channels: int, height: int, width: int, num_disp: int, seed: int
                                ) -> None:
    gen = torch.Generator().manual_seed(seed)
    left = torch.randn(batch, channels, height, width, generator=gen)
    right = torch.randn(batch, channels, height, width, generator=gen)
    expected = concat_cost_volume_loop(left, right, num_disp)
    assert torch.equal(concat_cost_volume(left, right, num_disp), expected)
    channels_last = concat_cost_volume(left, right, num_disp, torch.channels_last_3d)
    assert torch.equal(channels_last, expected)
    assert channels_last.is_contiguous(memory_format=torch.channels_last_3d)  # built in that layout, not converted


def test_layout_and_zero_region() -> None:
    left = torch.arange(1.0, 6.0).view(1, 1, 1, 5)
    right = -torch.arange(1.0, 6.0).view(1, 1, 1, 5)
    volume = concat_cost_volume(left, right, 3)
    assert volume.shape == (1, 2, 3, 1, 5)
    # d = 2: left kept for x ≥ 2, right shifted by 2, zeros for x < 2 in both halves
    assert volume[0, 0, 2, 0].tolist() == [0, 0, 3, 4, 5]
    assert volume[0, 1, 2, 0].tolist() == [0, 0, -1, -2, -3]


def test_gradients_equal_loop() -> None:
    left = torch.randn(2, 3, 4, 7, requires_grad=True)
    right = torch.randn(2, 3, 4, 7, requires_grad=True)
    weight = torch.randn(2, 6, 5, 4, 7)
    grads = []
    channels_last = lambda a, b, n: concat_cost_volume(a, b, n, torch.channels_last_3d)  # noqa: E731
    for fn in (concat_cost_volume_loop, concat_cost_volume, channels_last):
        (fn(left, right, 5) * weight).sum().backward()
        grads.append((left.grad.clone(), right.grad.clone()))
        left.grad = right.grad = None
    for got in grads[1:]:
        assert torch.allclose(got[0], grads[0][0]) and torch.allclose(got[1], grads[0][1])


def test_unsupported_memory_format_is_refused() -> None:
    left = torch.randn(1, 2, 3, 4)
    try:
        concat_cost_volume(left, left, 2, torch.channels_last)
    except ValueError as err:
        assert "memory_format" in str(err)
    else:
        raise AssertionError("channels_last (2D) was accepted for a 5D volume")
