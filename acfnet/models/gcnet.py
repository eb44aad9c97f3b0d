"""GC-Net (Kendall et al., ICCV 2017), the second backbone of the paper's appendix A, with our heads.

Table 1 of Kendall et al., with ``c = feature_channels`` and ``a = agg_channels`` (both 32 there):

- unary features (2D, shared by both views): 5×5 conv stride 2 (``c``) → ``n`` residual blocks of two
  3×3 convs (``n = 8``: layers 2–17) → 3×3 conv without BN / ReLU (layer 18):
  ``[B, 3, H, W]`` → ``[B, c, H/2, W/2]``;
- concatenation cost volume at 1/2 resolution with ``D/2`` candidates: ``[B, 2c, D/2, H/2, W/2]`` (layer 19);
- 3D encoder-decoder: 3D convs at 1/2 (``a``, layers 20–21), four stride-2 levels down to 1/32
  (``2a, 2a, 2a, 4a``: layers 22, 25, 28, 31, each reading the previous strided conv), two 3D convs on
  each level (23–24, 26–27, 29–30, 32–33), four stride-2 3D transposed convs back to 1/2 adding the
  level's skip (layers 34–37: + 30, 27, 24, 21); every conv is followed by BN and ReLU;
- a single output. The final upsampling to ``[B, 1, D, H, W]`` (layer 38: 3×3×3 transposed conv stride 2,
  no BN / ReLU) lives in the composer as :class:`acfnet.models.heads.TransposedConvUpsample`
  (``upsample = "deconv"``, the default for GC-Net), or a 3×3×3 conv ``a→1`` at 1/2 followed by trilinear
  interpolation (``upsample = "trilinear"``).

Encoder levels use ``ceil`` halving and the decoder is called with the skip's exact size, so any input size
works (no padding to a multiple of 64 needed).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def _conv_bn_relu_3d(in_channels: int, out_channels: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv3d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm3d(out_channels), nn.ReLU(inplace=True),
    )


class ResidualBlock2d(nn.Module):
    """``ReLU(x + BN(conv(ReLU(BN(conv(x))))))`` with 3×3 convs, ``[B, c, H, W]`` → same."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(channels)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(self.bn1(self.conv1(x)))
        return F.relu(x + self.bn2(self.conv2(out)))


class GCNetFeatures(nn.Module):
    """GC-Net unary features: image ``[B, 3, H, W]`` → ``[B, c, ceil(H/2), ceil(W/2)]`` (layers 1–18)."""

    def __init__(self, channels: int = 32, res_blocks: int = 8) -> None:
        super().__init__()
        self.conv0 = nn.Sequential(nn.Conv2d(3, channels, 5, stride=2, padding=2, bias=False), nn.BatchNorm2d(channels),
                                   nn.ReLU(inplace=True))
        self.blocks = nn.Sequential(*[ResidualBlock2d(channels) for _ in range(res_blocks)])
        self.last = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.last(self.blocks(self.conv0(image)))


class _DeconvBnRelu(nn.Module):
    """3×3×3 transposed conv stride 2 → BN → (+ skip) → ReLU, output sized like the skip."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.deconv = nn.ConvTranspose3d(in_channels, out_channels, 3, stride=2, padding=1, bias=False)
        self.bn = nn.BatchNorm3d(out_channels)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        out = self.deconv(x, output_size=list(skip.shape[-3:]))
        return F.relu(self.bn(out) + skip)


class GCNetAggregation(nn.Module):
    """GC-Net 3D encoder-decoder: volume ``[B, 2c, D/2, H/2, W/2]`` → ``[B, C_out, D/2, H/2, W/2]``.

    ``C_out = a`` (layer 37's output, the input of the learned final upsampling) when ``final_conv`` is
    False; with ``final_conv`` a 3×3×3 conv ``a→1`` (no BN / ReLU) is appended and ``C_out = 1`` (for the
    trilinear upsampling). Returns a one-element list, like the stacked hourglass returns three.
    """

    def __init__(self, in_channels: int = 64, channels: int = 32, final_conv: bool = False) -> None:
        super().__init__()
        a, a2, a4 = channels, 2 * channels, 4 * channels
        self.conv20 = _conv_bn_relu_3d(in_channels, a)
        self.conv21 = _conv_bn_relu_3d(a, a)
        # Level k: a stride-2 conv that reads the previous level's *strided* conv (22 ← 19, 25 ← 22,
        # 28 ← 25, 31 ← 28), and two convs on top of it giving the skip (24, 27, 30) / the bottom (33).
        self.down1 = _conv_bn_relu_3d(in_channels, a2, 2)                                   # layer 22, 1/4
        self.skip1 = nn.Sequential(_conv_bn_relu_3d(a2, a2), _conv_bn_relu_3d(a2, a2))   # 23-24
        self.down2 = _conv_bn_relu_3d(a2, a2, 2)                                            # layer 25, 1/8
        self.skip2 = nn.Sequential(_conv_bn_relu_3d(a2, a2), _conv_bn_relu_3d(a2, a2))   # 26-27
        self.down3 = _conv_bn_relu_3d(a2, a2, 2)                                            # layer 28, 1/16
        self.skip3 = nn.Sequential(_conv_bn_relu_3d(a2, a2), _conv_bn_relu_3d(a2, a2))   # 29-30
        self.down4 = _conv_bn_relu_3d(a2, a4, 2)                                            # layer 31, 1/32
        self.skip4 = nn.Sequential(_conv_bn_relu_3d(a4, a4), _conv_bn_relu_3d(a4, a4))   # 32-33
        self.up4 = _DeconvBnRelu(a4, a2)   # layer 34, + layer 30
        self.up3 = _DeconvBnRelu(a2, a2)   # layer 35, + layer 27
        self.up2 = _DeconvBnRelu(a2, a2)   # layer 36, + layer 24
        self.up1 = _DeconvBnRelu(a2, a)    # layer 37, + layer 21
        self.final = nn.Conv3d(a, 1, 3, padding=1, bias=False) if final_conv else None

    def forward(self, volume: torch.Tensor) -> list[torch.Tensor]:
        """Return ``[x]`` with ``x`` ``[B, C_out, D/2, H/2, W/2]`` (see the class docstring)."""
        skip21 = self.conv21(self.conv20(volume))
        level1 = self.down1(volume)
        level2 = self.down2(level1)
        level3 = self.down3(level2)
        bottom = self.skip4(self.down4(level3))
        out = self.up4(bottom, self.skip3(level3))
        out = self.up3(out, self.skip2(level2))
        out = self.up2(out, self.skip1(level1))
        out = self.up1(out, skip21)
        if self.final is not None:
            out = self.final(out)
        return [out]
