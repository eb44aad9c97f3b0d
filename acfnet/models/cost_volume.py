"""Concatenation cost volume (paper Table B, "Cost Volume"; GC-Net §3.2).

For every candidate disparity ``d`` the left features at column ``x`` are stacked with the right features at
column ``x − d``; columns with ``x < d`` (no right pixel) are zero in both halves, as in the official PSMNet
code. Layouts: features ``[B, C, H', W']`` → volume ``[B, 2C, D', H', W']`` with ``D'`` candidates
(``D/4`` for PSMNet at 1/4 resolution, ``D/2`` for GC-Net at 1/2).

:func:`concat_cost_volume` is vectorised (no Python loop over disparities: one strided window view of the
zero-padded right features, one broadcast copy of the left ones, one mask). :func:`concat_cost_volume_loop`
is the official per-disparity loop, kept as the reference for tests and the benchmark.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def _check(left: torch.Tensor, right: torch.Tensor, num_disp: int) -> None:
    if left.dim() != 4 or left.shape != right.shape:
        raise ValueError(f"cost volume: left and right features must both be [B, C, H, W] with the same shape, "
                         f"got {tuple(left.shape)} and {tuple(right.shape)}")
    if num_disp <= 0:
        raise ValueError(f"cost volume: num_disp must be positive, got {num_disp}")


def concat_cost_volume(left: torch.Tensor, right: torch.Tensor, num_disp: int,
                       memory_format: torch.memory_format = torch.contiguous_format) -> torch.Tensor:
    """Vectorised concatenation volume ``[B, 2C, num_disp, H, W]`` from features ``[B, C, H, W]``.

    ``volume[:, :C, d, :, x] = left[..., x]`` and ``volume[:, C:, d, :, x] = right[..., x - d]`` for
    ``x ≥ d``; zero for ``x < d``. Peak extra memory: the output plus one half-volume temporary (the
    disparity-ordered window copy). ``memory_format`` may be ``torch.channels_last_3d``.
    """
    _check(left, right, num_disp)
    batch, channels, height, width = left.shape
    volume = torch.empty((batch, 2 * channels, num_disp, height, width), dtype=left.dtype, device=left.device,
                         memory_format=memory_format)
    # Right half: windows over the right features padded with num_disp-1 zero columns on the left.
    # windows[..., k, x] = padded[..., k + x] = right[..., x - (num_disp - 1 - k)]  → disparity d = D'-1-k.
    padded = F.pad(right, (num_disp - 1, 0))
    windows = padded.unfold(3, width, 1)                  # [B, C, H, D', W]
    volume[:, channels:] = windows.permute(0, 1, 3, 2, 4).flip(2)
    # Left half: the same left features for every d, zeroed where x < d.
    volume[:, :channels] = left.unsqueeze(2)
    disparities = torch.arange(num_disp, device=left.device).view(num_disp, 1, 1)
    columns = torch.arange(width, device=left.device).view(1, 1, width)
    keep = (columns >= disparities).to(left.dtype)        # [D', 1, W]
    volume[:, :channels] *= keep
    return volume


def concat_cost_volume_loop(left: torch.Tensor, right: torch.Tensor, num_disp: int) -> torch.Tensor:
    """Reference: the official PSMNet per-disparity loop (one slice assignment per ``d``). Same output."""
    _check(left, right, num_disp)
    batch, channels, height, width = left.shape
    volume = left.new_zeros(batch, 2 * channels, num_disp, height, width)
    for d in range(num_disp):
        if d > 0:
            volume[:, :channels, d, :, d:] = left[:, :, :, d:]
            volume[:, channels:, d, :, d:] = right[:, :, :, :-d]
        else:
            volume[:, :channels, d] = left
            volume[:, channels:, d] = right
    return volume
