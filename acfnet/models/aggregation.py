"""PSMNet stacked-hourglass cost aggregation with three cumulative outputs (paper Table B, "Cost Aggregation").

Module names follow the official ``stackhourglass.py`` (``dres0``, ``dres1``, ``dres2/3/4`` hourglasses,
``classif1/2/3``), so the official state-dict keys map one to one (prefixed ``aggregation.`` in our model).

The wiring is the official code's, which differs a little from the paper's table:

    cost0 = dres1(dres0(V)) + dres0(V)
    out1, pre1, post1 = dres2(cost0, presqu=None, postsqu=None);  out1 += cost0
    out2, pre2, post2 = dres3(out1,  presqu=pre1, postsqu=post1); out2 += cost0
    out3, pre3, post3 = dres4(out2,  presqu=pre1, postsqu=post2); out3 += cost0   (pre2 in the authors' AcfNet)
    cost1 = classif1(out1);  cost2 = classif2(out2) + cost1;  cost3 = classif3(out3) + cost2

and inside an hourglass (``x`` at 1/4, ``pre``/``post`` at 1/8, the bottleneck at 1/16 of ``D, H, W``):

    pre  = ReLU(conv2(conv1(x)) + postsqu)          (no addition when postsqu is None)
    post = ReLU(conv5(conv4(conv3(pre))) + presqu)   (+ pre when presqu is None)
    out  = conv6(post)

Layouts: input volume ``[B, 2C, D/4, H/4, W/4]`` → three costs ``[B, 1, D/4, H/4, W/4]``, **costs** (low = good)
where released PSMNet weights give scores: :mod:`acfnet.models.psmnet_import` negates them.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def convbn_3d(in_channels: int, out_channels: int, kernel_size: int, stride: int, pad: int) -> nn.Sequential:
    """Conv3d (no bias) → BatchNorm3d (official ``convbn_3d``)."""
    return nn.Sequential(
        nn.Conv3d(in_channels, out_channels, kernel_size, stride=stride, padding=pad, bias=False),
        nn.BatchNorm3d(out_channels),
    )


class Hourglass(nn.Module):
    """Official PSMNet 3D hourglass: ``[B, c, D', H', W']`` → ``(out [B, c, …], pre, post [B, 2c, …/2])``.

    ``D', H', W'`` must be divisible by 4 (two stride-2 levels with ``output_padding=1`` transposed convs).
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        c2 = 2 * channels
        self.conv1 = nn.Sequential(convbn_3d(channels, c2, 3, 2, 1), nn.ReLU(inplace=True))
        self.conv2 = convbn_3d(c2, c2, 3, 1, 1)
        self.conv3 = nn.Sequential(convbn_3d(c2, c2, 3, 2, 1), nn.ReLU(inplace=True))
        self.conv4 = nn.Sequential(convbn_3d(c2, c2, 3, 1, 1), nn.ReLU(inplace=True))
        self.conv5 = nn.Sequential(
            nn.ConvTranspose3d(c2, c2, 3, padding=1, output_padding=1, stride=2, bias=False), nn.BatchNorm3d(c2)
        )
        self.conv6 = nn.Sequential(
            nn.ConvTranspose3d(c2, channels, 3, padding=1, output_padding=1, stride=2, bias=False),
            nn.BatchNorm3d(channels),
        )

    def forward(self, x: torch.Tensor, presqu: torch.Tensor | None, postsqu: torch.Tensor | None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        pre = self.conv2(self.conv1(x))                   # 1/4 → 1/8
        pre = F.relu(pre + postsqu) if postsqu is not None else F.relu(pre)
        out = self.conv4(self.conv3(pre))                 # 1/8 → 1/16
        post = F.relu(self.conv5(out) + (presqu if presqu is not None else pre))   # 1/16 → 1/8
        out = self.conv6(post)                            # 1/8 → 1/4
        return out, pre, post


def _classifier(channels: int) -> nn.Sequential:
    return nn.Sequential(
        convbn_3d(channels, channels, 3, 1, 1), nn.ReLU(inplace=True),
        nn.Conv3d(channels, 1, kernel_size=3, padding=1, stride=1, bias=False),
    )


class StackedHourglass(nn.Module):
    """PSMNet's 3D aggregation: volume ``[B, 2C, D', H', W']`` → 3 cumulative costs ``[B, 1, D', H', W']``.

    ``in_channels`` is the volume width ``2C`` (64), ``channels`` the aggregation width (32).
    ``third_presqu``: the ``presqu`` of the third hourglass, ``"pre1"`` (official PSMNet) or ``"pre2"`` (the
    authors' AcfNet code, ``model.hourglass3_presqu``).
    """

    def __init__(self, in_channels: int = 64, channels: int = 32, third_presqu: str = "pre1") -> None:
        super().__init__()
        if third_presqu not in ("pre1", "pre2"):
            raise ValueError(f"StackedHourglass: third_presqu must be 'pre1' or 'pre2', got {third_presqu!r}")
        self.third_presqu = third_presqu
        self.dres0 = nn.Sequential(
            convbn_3d(in_channels, channels, 3, 1, 1), nn.ReLU(inplace=True),
            convbn_3d(channels, channels, 3, 1, 1), nn.ReLU(inplace=True),
        )
        self.dres1 = nn.Sequential(
            convbn_3d(channels, channels, 3, 1, 1), nn.ReLU(inplace=True), convbn_3d(channels, channels, 3, 1, 1)
        )
        self.dres2 = Hourglass(channels)
        self.dres3 = Hourglass(channels)
        self.dres4 = Hourglass(channels)
        self.classif1 = _classifier(channels)
        self.classif2 = _classifier(channels)
        self.classif3 = _classifier(channels)

    def forward(self, volume: torch.Tensor) -> list[torch.Tensor]:
        """Return ``[cost1, cost2, cost3]``, each ``[B, 1, D', H', W']``, first → last (cumulative)."""
        cost0 = self.dres0(volume)
        cost0 = self.dres1(cost0) + cost0
        out1, pre1, post1 = self.dres2(cost0, None, None)
        out1 = out1 + cost0
        out2, pre2, post2 = self.dres3(out1, pre1, post1)
        out2 = out2 + cost0
        out3, _, _ = self.dres4(out2, pre2 if self.third_presqu == "pre2" else pre1, post2)
        out3 = out3 + cost0
        cost1 = self.classif1(out1)
        cost2 = self.classif2(out2) + cost1
        cost3 = self.classif3(out3) + cost2
        return [cost1, cost2, cost3]
