"""The full-resolution heads: GC-Net's learned upsampling and the CENet (Eq. 5); the disparity head (Eq. 1)
is :func:`acfnet.functional.soft_argmin`, the PSMNet upsamplers are in :mod:`acfnet.models.upsample`.

:class:`TransposedConvUpsample` (GC-Net's final layer) implements their
:class:`~acfnet.models.upsample.CostUpsampler` interface, ``upsample_rows`` included, so the composer can run the
full-resolution stage over bands of rows (``ModelConfig.inference_chunk_rows``) for every backbone.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from acfnet.models.upsample import CostUpsampler


def _transposed_conv_rows(row_start: int, row_stop: int, kernel: int, stride: int, padding: int,
                          in_rows: int) -> tuple[int, int]:
    """Input rows ``[lo, hi)`` that contribute to output rows ``[row_start, row_stop)`` of a transposed conv.

    Output row ``y`` receives input row ``i`` iff ``0 ≤ y + padding − stride·i ≤ kernel − 1``.
    """
    lo = max(0, -((kernel - 1 - padding - row_start) // stride))       # ceil((y + p − k + 1) / s)
    hi = min(in_rows, (row_stop - 1 + padding) // stride + 1)
    return lo, hi


def bilinear_kernel_(weight: torch.Tensor, stride: int) -> torch.Tensor:
    """Fill a ``[1, 1, k, k, k]`` transposed-conv weight with the separable linear-interpolation kernel.

    ``w[i] = 1 − |i − c| / stride`` with ``c = (k − 1) / 2`` per axis (for ``k = 8, stride = 4``:
    ``1/8, 3/8, 5/8, 7/8, 7/8, 5/8, 3/8, 1/8``); interior outputs are convex combinations of the inputs.
    """
    k = weight.shape[-1]
    center = (k - 1) / 2.0
    taps = 1.0 - (torch.arange(k, dtype=torch.float64) - center).abs() / stride
    kernel = taps[:, None, None] * taps[None, :, None] * taps[None, None, :]
    with torch.no_grad():
        weight.copy_(kernel.to(weight.dtype).expand_as(weight))
    return weight


class TransposedConvUpsample(CostUpsampler):
    """Strided learned upsampling ``[B, C_in, D', H', W']`` → ``[B, 1, D, H, W]`` (GC-Net's layer 38).

    ``ConvTranspose3d(C_in, 1, kernel, stride, padding, bias=False)`` called with the exact output size,
    so odd full-resolution sizes work.
    """

    def __init__(self, in_channels: int, kernel: int = 3, stride: int = 2, padding: int = 1) -> None:
        super().__init__()
        self.kernel, self.stride, self.padding = kernel, stride, padding
        self.deconv = nn.ConvTranspose3d(in_channels, 1, kernel, stride=stride, padding=padding, bias=False)

    def output_size(self, x: torch.Tensor, size: Sequence[int] | None = None) -> tuple[int, int, int]:
        if size is None:
            return (self.stride * x.shape[2], self.stride * x.shape[3], self.stride * x.shape[4])
        full = tuple(int(v) for v in size)
        for axis, (low, high) in enumerate(zip(x.shape[2:], full)):
            if not self.stride * low - self.stride + 1 <= high <= self.stride * low:
                raise ValueError(f"TransposedConvUpsample: axis {axis} of size {low} cannot give {high} "
                                 f"(stride {self.stride}: between {self.stride * low - self.stride + 1} and "
                                 f"{self.stride * low})")
        return full  # type: ignore[return-value]

    def forward(self, x: torch.Tensor, size: Sequence[int] | None = None,
                chunk_rows: int | None = None) -> torch.Tensor:
        """``[B, C_in, D', H', W']`` → ``[B, 1, D, H, W]`` (``size`` default: ``stride ×`` the input)."""
        return self.deconv(x, output_size=list(self.output_size(x, size)))

    def upsample_rows(self, x: torch.Tensor, start: int, stop: int,
                      size: Sequence[int] | None = None) -> torch.Tensor:
        """Output rows ``[start, stop)`` only, ``[B, 1, D, stop − start, W]``, exactly those of :meth:`forward`."""
        depth, _, width = self._checked_rows(x, start, stop, size)
        lo, hi = _transposed_conv_rows(start, stop, self.kernel, self.stride, self.padding, x.shape[-2])
        # On the input slice [lo, hi) with an output of stride·(hi − lo) rows, slice row z is global z + s·lo.
        band = self.deconv(x[..., lo:hi, :], output_size=[depth, self.stride * (hi - lo), width])
        return band[..., start - self.stride * lo:stop - self.stride * lo, :]


class ConfidenceNet(nn.Module):
    """CENet (paper Table B; Eq. 5): cost ``[B, D, H, W]`` (candidates as channels) → logit ``[B, H, W]``.

    ``Conv2d(D→w, 3×3, no bias) → BN → ReLU → Conv2d(w→1, 1×1)`` (that bias only if ``bias``; the authors' code
    has none); the confidence is ``f = sigmoid(logit)`` and ``σ = s·(1 − f) + ε``
    (:func:`acfnet.objective.sigma.sigma_from_logit`). The logit is returned so that the
    confidence loss (Eq. 8) can use log-sigmoid; it is float32 whatever the autocast dtype.
    """

    def __init__(self, max_disp: int, channels: int = 48, bias: bool = True) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(max_disp, channels, kernel_size=3, padding=1, bias=False)
        self.bn = nn.BatchNorm2d(channels)
        self.conv2 = nn.Conv2d(channels, 1, kernel_size=1, bias=bias)
        #: run the convolutions in ``torch.channels_last`` (set by :meth:`use_channels_last`).
        self.channels_last = False

    def use_channels_last(self) -> ConfidenceNet:
        """Weights and activations in ``torch.channels_last`` (``prepare_model`` with ``model.channels_last``).

        The cost arrives as a contiguous ``[B, D, H, W]``; one layout change up front lets oneDNN run both
        convolutions and their backward without reordering (figure: docs/performance.md).
        """
        self.to(memory_format=torch.channels_last)
        self.channels_last = True
        return self

    def forward(self, cost: torch.Tensor) -> torch.Tensor:
        if self.channels_last:
            cost = cost.contiguous(memory_format=torch.channels_last)
        hidden = F.relu(self.bn(self.conv1(cost)))
        return self.conv2(hidden).squeeze(1).float()
