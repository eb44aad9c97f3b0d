"""An independent re-implementation of the official PSMNet ``stackhourglass`` forward (eval mode).

Written from the official ``submodule.py`` / ``stackhourglass.py`` directly on an official state dict (keys
without ``module.``), with functional ops only, the per-disparity loop cost volume, ``softmax(+score)`` and the
old ``align_corners=True`` interpolation. It shares no code with :mod:`acfnet.models`, so agreement checks the
key mapping, the hourglass wiring and the sign convention of the importer.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
import torch.nn.functional as F

State = Mapping[str, torch.Tensor]


def _bn(x: torch.Tensor, sd: State, prefix: str) -> torch.Tensor:
    return F.batch_norm(x, sd[f"{prefix}.running_mean"], sd[f"{prefix}.running_var"], sd[f"{prefix}.weight"],
                        sd[f"{prefix}.bias"], training=False, eps=1e-5)


def _convbn(x: torch.Tensor, sd: State, prefix: str, stride: int = 1, dilation: int = 1) -> torch.Tensor:
    weight = sd[f"{prefix}.0.weight"]
    k = weight.shape[-1]
    pad = dilation if dilation > 1 else (k - 1) // 2
    return _bn(F.conv2d(x, weight, stride=stride, padding=pad, dilation=dilation), sd, f"{prefix}.1")


def _convbn3d(x: torch.Tensor, sd: State, prefix: str, stride: int = 1) -> torch.Tensor:
    return _bn(F.conv3d(x, sd[f"{prefix}.0.weight"], stride=stride, padding=1), sd, f"{prefix}.1")


def _block(x: torch.Tensor, sd: State, prefix: str, stride: int, dilation: int) -> torch.Tensor:
    out = F.relu(_convbn(x, sd, f"{prefix}.conv1.0", stride, dilation))
    out = _convbn(out, sd, f"{prefix}.conv2", 1, dilation)
    if f"{prefix}.downsample.0.weight" in sd:
        x = _bn(F.conv2d(x, sd[f"{prefix}.downsample.0.weight"], stride=stride), sd, f"{prefix}.downsample.1")
    return out + x


def _layer(x: torch.Tensor, sd: State, name: str, stride: int, dilation: int) -> torch.Tensor:
    index = 0
    while f"feature_extraction.{name}.{index}.conv1.0.0.weight" in sd:
        x = _block(x, sd, f"feature_extraction.{name}.{index}", stride if index == 0 else 1, dilation)
        index += 1
    return x


def features(x: torch.Tensor, sd: State, pools: tuple[int, ...]) -> torch.Tensor:
    p = "feature_extraction"
    out = F.relu(_convbn(x, sd, f"{p}.firstconv.0", stride=2))
    out = F.relu(_convbn(out, sd, f"{p}.firstconv.2"))
    out = F.relu(_convbn(out, sd, f"{p}.firstconv.4"))
    out = _layer(out, sd, "layer1", 1, 1)
    raw = _layer(out, sd, "layer2", 2, 1)
    out = _layer(raw, sd, "layer3", 1, 1)
    skip = _layer(out, sd, "layer4", 1, 2)
    size = skip.shape[-2:]
    branches = []
    for index, pool in enumerate(pools, start=1):
        b = F.avg_pool2d(skip, pool, stride=pool)
        b = F.relu(_convbn(b, sd, f"{p}.branch{index}.1"))
        branches.append(F.interpolate(b, size=size, mode="bilinear", align_corners=True))
    # official order: output_raw, output_skip, branch4, branch3, branch2, branch1
    cat = torch.cat([raw, skip, *branches[::-1]], dim=1)
    out = F.relu(_convbn(cat, sd, f"{p}.lastconv.0"))
    return F.conv2d(out, sd[f"{p}.lastconv.2.weight"])


def _hourglass(x, presqu, postsqu, sd: State, p: str):
    out = F.relu(_convbn3d(x, sd, f"{p}.conv1.0", stride=2))
    pre = _convbn3d(out, sd, f"{p}.conv2")
    pre = F.relu(pre + postsqu) if postsqu is not None else F.relu(pre)
    out = F.relu(_convbn3d(pre, sd, f"{p}.conv3.0", stride=2))
    out = F.relu(_convbn3d(out, sd, f"{p}.conv4.0"))
    up = _bn(F.conv_transpose3d(out, sd[f"{p}.conv5.0.weight"], stride=2, padding=1, output_padding=1), sd,
             f"{p}.conv5.1")
    post = F.relu(up + presqu) if presqu is not None else F.relu(up + pre)
    out = _bn(F.conv_transpose3d(post, sd[f"{p}.conv6.0.weight"], stride=2, padding=1, output_padding=1), sd,
              f"{p}.conv6.1")
    return out, pre, post


def _classif(x: torch.Tensor, sd: State, p: str) -> torch.Tensor:
    out = F.relu(_convbn3d(x, sd, f"{p}.0"))
    return F.conv3d(out, sd[f"{p}.2.weight"], padding=1)


def official_disparity(left: torch.Tensor, right: torch.Tensor, sd: State, maxdisp: int,
                       pools: tuple[int, ...] = (64, 32, 16, 8)) -> torch.Tensor:
    """Official PSMNet eval forward: ``pred3`` ``[B, H, W]`` from ``softmax(+score)``."""
    ref, tgt = features(left, sd, pools), features(right, sd, pools)
    b, c, h, w = ref.shape
    cost = ref.new_zeros(b, 2 * c, maxdisp // 4, h, w)
    for i in range(maxdisp // 4):
        if i > 0:
            cost[:, :c, i, :, i:] = ref[:, :, :, i:]
            cost[:, c:, i, :, i:] = tgt[:, :, :, :-i]
        else:
            cost[:, :c, i] = ref
            cost[:, c:, i] = tgt
    cost0 = F.relu(_convbn3d(cost, sd, "dres0.0"))
    cost0 = F.relu(_convbn3d(cost0, sd, "dres0.2"))
    cost0 = _convbn3d(F.relu(_convbn3d(cost0, sd, "dres1.0")), sd, "dres1.2") + cost0
    out1, pre1, post1 = _hourglass(cost0, None, None, sd, "dres2")
    out1 = out1 + cost0
    out2, _, post2 = _hourglass(out1, pre1, post1, sd, "dres3")
    out2 = out2 + cost0
    out3, _, _ = _hourglass(out2, pre1, post2, sd, "dres4")
    out3 = out3 + cost0
    cost1 = _classif(out1, sd, "classif1")
    cost2 = _classif(out2, sd, "classif2") + cost1
    cost3 = _classif(out3, sd, "classif3") + cost2
    cost3 = F.interpolate(cost3, size=(maxdisp, left.shape[2], left.shape[3]), mode="trilinear",
                          align_corners=True).squeeze(1)
    prob = F.softmax(cost3, dim=1)
    disp = torch.arange(maxdisp, dtype=prob.dtype).view(1, maxdisp, 1, 1)
    return (prob * disp).sum(1)
