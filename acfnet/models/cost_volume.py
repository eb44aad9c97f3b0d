"""Concatenation cost volume (paper Table B, "Cost Volume"; GC-Net §3.2).

For every candidate disparity ``d`` the left features at column ``x`` are stacked with the right features at
column ``x − d``; columns with ``x < d`` (no right pixel) are zero in both halves, as in the official PSMNet
code. Layouts: features ``[B, C, H', W']`` → volume ``[B, 2C, D', H', W']`` with ``D'`` candidates
(``D/4`` for PSMNet at 1/4 resolution, ``D/2`` for GC-Net at 1/2).

:func:`concat_cost_volume` is vectorised (no Python loop over disparities); :func:`concat_cost_volume_loop` is
the official per-disparity loop, kept as the reference for tests and the benchmark.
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
    ``x ≥ d``; zero for ``x < d``. ``memory_format``: ``torch.contiguous_format`` (default) or
    ``torch.channels_last_3d``; each is built directly in its layout, in one pass over the volume:

    * contiguous: one ``gather`` along W from the zero-padded ``[left, right]`` features (expanded, not
      copied, over the candidates), with index ``x`` (left; the zero column where ``x < d``) or ``x − d``
      (right; the zero padding where ``x < d``); backward is one scatter-add into the feature tensors.
    * channels_last_3d: the volume's memory is ``[B, D', H, W, 2C]``, i.e. for every ``(d, y, x)`` a left and
      a right run of ``C`` contiguous channels. One ``index_select`` copies those runs from the features laid
      out as rows ``[B, H·(D' + W)·2, C]`` (left/right interleaved, zero columns first); backward is one
      ``index_add`` into those rows, instead of the gather followed by a layout change, whose backward
      is several times slower (figures: ``docs/performance.md``, "Figures behind design choices").
    """
    _check(left, right, num_disp)
    if memory_format == torch.channels_last_3d:
        return _concat_channels_last(left, right, num_disp)
    if memory_format != torch.contiguous_format:
        raise ValueError(f"cost volume: memory_format must be contiguous_format or channels_last_3d, got "
                         f"{memory_format}")
    batch, channels, height, width = left.shape
    source = F.pad(torch.cat([left, right], 1), (num_disp - 1, 0))  # [B, 2C, H, D' − 1 + W], zeros first
    disparities = torch.arange(num_disp, device=left.device).view(num_disp, 1)
    columns = torch.arange(width, device=left.device).view(1, width)
    left_index = torch.where(columns >= disparities, columns + num_disp - 1, 0)  # [D', W]
    right_index = columns - disparities + num_disp - 1
    index = torch.stack([left_index, right_index]).repeat_interleave(channels, 0)  # [2C, D', W]
    index = index.view(1, 2 * channels, num_disp, 1, width).expand(batch, -1, -1, height, -1)
    expanded = source.unsqueeze(2).expand(-1, -1, num_disp, -1, -1)
    return torch.gather(expanded, 4, index)


def _concat_channels_last(left: torch.Tensor, right: torch.Tensor, num_disp: int) -> torch.Tensor:
    """The volume of :func:`concat_cost_volume` in ``channels_last_3d``, built by one ``index_select``."""
    batch, channels, height, width = left.shape
    padded_width = num_disp + width
    source = F.pad(torch.cat([left, right], 1), (num_disp, 0))      # [B, 2C, H, D' + W], zero columns first
    rows = source.view(batch, 2, channels, height, padded_width).permute(0, 3, 4, 1, 2)  # [B, H, D'+W, 2, C]
    rows = rows.reshape(batch, height * padded_width * 2, channels)
    device = left.device
    d = torch.arange(num_disp, device=device).view(num_disp, 1, 1)
    y = torch.arange(height, device=device).view(1, height, 1)
    x = torch.arange(width, device=device).view(1, 1, width)
    inside = x >= d
    left_column = torch.where(inside, x + num_disp, 0)               # column 0 is zero padding
    right_column = torch.where(inside, x - d + num_disp, 0)
    index = torch.stack([(y * padded_width + left_column) * 2, (y * padded_width + right_column) * 2 + 1], -1)
    volume = rows.index_select(1, index.reshape(-1))                 # [B, D'·H·W·2, C]
    return volume.view(batch, num_disp, height, width, 2 * channels).permute(0, 4, 1, 2, 3)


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
