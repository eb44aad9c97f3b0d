"""PSMNet feature extraction with spatial pyramid pooling (paper Table B, "Feature Extraction").

Module names and nesting follow the official PSMNet code (``submodule.py``) so that the state-dict keys are
the official ones (``firstconv.0.0.weight``, ``layer2.0.downsample.1.running_var``, ``branch1.1.0.weight``,
``lastconv.2.weight``, …) and released checkpoints load one to one (see ``psmnet_import.py``).

Where the official code differs from the paper's table (dilations, SPP 1×1 convolutions, no ReLU after the residual
sums, concatenation order) we follow the code, whose weights we import (docs/model.md lists the differences).

Layouts: input image ``[B, 3, H, W]`` → features ``[B, C, H/4, W/4]`` with ``C = feature_channels`` (32).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def convbn(in_channels: int, out_channels: int, kernel_size: int, stride: int, pad: int, dilation: int
           ) -> nn.Sequential:
    """Conv2d (no bias) → BatchNorm2d; padding = dilation when dilated (official ``convbn``)."""
    padding = dilation if dilation > 1 else pad
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, kernel_size, stride=stride, padding=padding, dilation=dilation,
                  bias=False),
        nn.BatchNorm2d(out_channels),
    )


class BasicBlock(nn.Module):
    """Residual block ``x + BN(conv(ReLU(BN(conv(x)))))`` — no ReLU after the sum (official PSMNet).

    ``[B, C_in, H, W]`` → ``[B, C_out, H/stride, W/stride]``; ``downsample`` (1×1 conv + BN) adapts the skip.
    """

    def __init__(self, in_channels: int, channels: int, stride: int, downsample: nn.Module | None, pad: int,
                 dilation: int) -> None:
        super().__init__()
        self.conv1 = nn.Sequential(convbn(in_channels, channels, 3, stride, pad, dilation), nn.ReLU(inplace=True))
        self.conv2 = convbn(channels, channels, 3, 1, pad, dilation)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.conv2(self.conv1(x))
        skip = x if self.downsample is None else self.downsample(x)
        return out + skip


def _residual_layer(in_channels: int, channels: int, blocks: int, stride: int, dilation: int) -> nn.Sequential:
    """``blocks`` BasicBlocks; the first one strides and carries the 1×1 downsample when shapes change."""
    downsample = None
    if stride != 1 or in_channels != channels:
        downsample = nn.Sequential(
            nn.Conv2d(in_channels, channels, kernel_size=1, stride=stride, bias=False), nn.BatchNorm2d(channels)
        )
    layers = [BasicBlock(in_channels, channels, stride, downsample, 1, dilation)]
    layers += [BasicBlock(channels, channels, 1, None, 1, dilation) for _ in range(1, blocks)]
    return nn.Sequential(*layers)


class PSMNetFeatures(nn.Module):
    """PSMNet 2D feature extraction with SPP: ``[B, 3, H, W]`` → ``[B, C, ceil(H/4), ceil(W/4)]``.

    ``channels`` is ``C`` (official 32); internal widths are ``C, 2C, 4C, 4C`` for conv1_x … conv4_x, the
    SPP branches have ``C`` channels each, the concatenation ``10C`` (320) and the fusion ``4C`` (128) → ``C``.
    ``pools`` are the SPP average-pool sizes at 1/4 resolution (official 64, 32, 16, 8); the branches are named
    ``branch1`` … ``branchN`` from the largest pool, and the upsampled branches are concatenated in reverse
    order (``branchN`` first), as in the official code.
    """

    def __init__(self, channels: int = 32, pools: tuple[int, ...] = (64, 32, 16, 8),
                 res_blocks: tuple[int, int, int, int] = (3, 16, 3, 3), align_corners: bool = False) -> None:
        super().__init__()
        c = channels
        self.pools = tuple(pools)
        self.align_corners = align_corners
        self.firstconv = nn.Sequential(
            convbn(3, c, 3, 2, 1, 1), nn.ReLU(inplace=True),
            convbn(c, c, 3, 1, 1, 1), nn.ReLU(inplace=True),
            convbn(c, c, 3, 1, 1, 1), nn.ReLU(inplace=True),
        )
        self.layer1 = _residual_layer(c, c, res_blocks[0], stride=1, dilation=1)
        self.layer2 = _residual_layer(c, 2 * c, res_blocks[1], stride=2, dilation=1)
        self.layer3 = _residual_layer(2 * c, 4 * c, res_blocks[2], stride=1, dilation=1)
        self.layer4 = _residual_layer(4 * c, 4 * c, res_blocks[3], stride=1, dilation=2)
        for index, pool in enumerate(self.pools, start=1):
            branch = nn.Sequential(
                nn.AvgPool2d((pool, pool), stride=(pool, pool)), convbn(4 * c, c, 1, 1, 0, 1), nn.ReLU(inplace=True)
            )
            self.add_module(f"branch{index}", branch)
        concat_channels = 2 * c + 4 * c + len(self.pools) * c
        self.lastconv = nn.Sequential(
            convbn(concat_channels, 4 * c, 3, 1, 1, 1), nn.ReLU(inplace=True),
            nn.Conv2d(4 * c, c, kernel_size=1, padding=0, stride=1, bias=False),
        )

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """``image`` ``[B, 3, H, W]`` (ImageNet-normalised) → features ``[B, C, H/4, W/4]``."""
        out = self.layer1(self.firstconv(image))
        raw = self.layer2(out)                 # conv2_16, [B, 2C, H/4, W/4]
        skip = self.layer4(self.layer3(raw))   # conv4_3,  [B, 4C, H/4, W/4]
        height, width = skip.shape[-2:]
        if min(height, width) < max(self.pools):
            raise ValueError(
                f"PSMNet SPP: the 1/4-resolution feature map is {height}×{width}, smaller than the largest "
                f"pool {max(self.pools)} (model.spp_pools={list(self.pools)}); use an input of at least "
                f"{4 * max(self.pools)} pixels per side or smaller model.spp_pools"
            )
        branches = [F.interpolate(getattr(self, f"branch{index}")(skip), size=(height, width), mode="bilinear",
                                  align_corners=self.align_corners) for index in range(len(self.pools), 0, -1)]
        return self.lastconv(torch.cat([raw, skip, *branches], dim=1))


def init_psmnet_weights(module: nn.Module) -> None:
    """Official PSMNet initialisation: conv weights ~ N(0, sqrt(2 / (k·k(·k)·C_out))), BN weight 1 bias 0.

    Transposed convolutions keep PyTorch's default (as in the official code, whose loop only matches
    ``nn.Conv2d`` / ``nn.Conv3d``); callers re-initialise special layers (the upsampling deconv) afterwards.
    """
    for m in module.modules():
        if type(m) in (nn.Conv2d, nn.Conv3d):
            n = m.out_channels * math.prod(m.kernel_size)
            nn.init.normal_(m.weight, 0.0, (2.0 / n) ** 0.5)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, (nn.BatchNorm2d, nn.BatchNorm3d)):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
