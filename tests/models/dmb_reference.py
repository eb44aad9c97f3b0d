"""An independent eval-mode forward of the authors' AcfNet (DenseMatchingBenchmark @010aeb66), from its state dict.

Written from DMB's ``backbones/PSMNet.py``, ``cost_processors/utils/cat_fms.py`` (the per-disparity loop),
``cost_processors/aggregators/AcfNet.py`` with ``utils/hourglass.py``, ``cmn/cmn.py`` and
``disp_predictors/faster_soft_argmin.py``, on the raw DMB keys (``module.`` stripped) with
``torch.nn.functional`` only: every convolution uses its own bias where the file has one (the nine before a
BatchNorm), the third hourglass takes ``pre2``, the classifiers' outputs are **scores** (``softmax(+x)``), the
CENets read those scores, the SPP upsampling uses ``align_corners=True`` and the soft argmin multiplies by
the file's ``disp_regression`` weight. It shares no code with :mod:`acfnet.models`, so agreement with our
converted model checks the key mapping, the sign change, the folded biases and the new model options.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F

State = Mapping[str, torch.Tensor]
AGG = "cost_processor.aggregator."


def _bn(x: torch.Tensor, sd: State, prefix: str) -> torch.Tensor:
    return F.batch_norm(x, sd[f"{prefix}.running_mean"], sd[f"{prefix}.running_var"], sd[f"{prefix}.weight"],
                        sd[f"{prefix}.bias"], training=False, eps=1e-5)


def _conv_bn(x: torch.Tensor, sd: State, prefix: str, *, stride: int = 1, padding: int = 1, dilation: int = 1,
             transposed: bool = False) -> torch.Tensor:
    """DMB's ``conv(3d)_bn`` / ``deconv3d_bn``: ``Sequential(conv (bias if stored), BatchNorm)`` at ``prefix``."""
    weight, bias = sd[f"{prefix}.0.weight"], sd.get(f"{prefix}.0.bias")
    if transposed:
        out = F.conv_transpose3d(x, weight, bias, stride=2, padding=1, output_padding=1)
    elif weight.dim() == 5:
        out = F.conv3d(x, weight, bias, stride=stride, padding=padding)
    else:
        out = F.conv2d(x, weight, bias, stride=stride, padding=padding, dilation=dilation)
    return _bn(out, sd, f"{prefix}.1")


def _blocks(sd: State, layer: int) -> int:
    return len({int(m.group(1)) for k in sd if (m := re.match(rf"^backbone\.layer{layer}\.(\d+)\.", k))})


def _residual_layer(x: torch.Tensor, sd: State, layer: int, stride: int, dilation: int) -> torch.Tensor:
    pad = dilation if dilation > 1 else 1
    for block in range(_blocks(sd, layer)):
        p = f"backbone.layer{layer}.{block}"
        s = stride if block == 0 else 1
        out = F.relu(_conv_bn(x, sd, f"{p}.conv1", stride=s, padding=pad, dilation=dilation))
        out = _conv_bn(out, sd, f"{p}.conv2", padding=pad, dilation=dilation)
        skip = _conv_bn(x, sd, f"{p}.downsample", stride=s, padding=0) if f"{p}.downsample.0.weight" in sd else x
        x = out + skip
    return x


def features(image: torch.Tensor, sd: State, pools: Sequence[int]) -> torch.Tensor:
    """``PSMNetBackbone._forward``: ``[B, 3, H, W]`` → ``[B, 32, H/4, W/4]``."""
    x = image
    for i in range(3):
        x = F.relu(_conv_bn(x, sd, f"backbone.firstconv.{i}", stride=2 if i == 0 else 1))
    x = _residual_layer(x, sd, 1, 1, 1)
    out_4_0 = _residual_layer(x, sd, 2, 2, 1)
    out_8 = _residual_layer(_residual_layer(out_4_0, sd, 3, 1, 1), sd, 4, 1, 2)
    size = out_8.shape[-2:]
    branches = {}
    for index, pool in enumerate(pools, start=1):
        b = F.avg_pool2d(out_8, pool, stride=pool)
        b = F.relu(_conv_bn(b, sd, f"backbone.branch{index}.1", padding=0))
        branches[index] = F.interpolate(b, size, mode="bilinear", align_corners=True)
    cat = torch.cat([out_4_0, out_8, *(branches[i] for i in sorted(branches, reverse=True))], dim=1)
    out = F.relu(_conv_bn(cat, sd, "backbone.lastconv.0"))
    return F.conv2d(out, sd["backbone.lastconv.1.weight"])


def cat_fms(left: torch.Tensor, right: torch.Tensor, disparities: int) -> torch.Tensor:
    """DMB's ``cat_fms`` loop: ``[B, 2C, D/4, h, w]``, zero where ``x < d``."""
    b, c, h, w = left.shape
    volume = left.new_zeros(b, 2 * c, disparities, h, w)
    for d in range(disparities):
        if d == 0:
            volume[:, :c, 0], volume[:, c:, 0] = left, right
        else:
            volume[:, :c, d, :, d:] = left[:, :, :, d:]
            volume[:, c:, d, :, d:] = right[:, :, :, :-d]
    return volume


def _hourglass(x: torch.Tensor, sd: State, name: str, presqu: torch.Tensor | None,
               postsqu: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    p = f"{AGG}{name}"
    out = F.relu(_conv_bn(x, sd, f"{p}.conv1", stride=2))
    pre = _conv_bn(out, sd, f"{p}.conv2")
    pre = F.relu(pre + postsqu) if postsqu is not None else F.relu(pre)
    out = F.relu(_conv_bn(pre, sd, f"{p}.conv3", stride=2))
    out = F.relu(_conv_bn(out, sd, f"{p}.conv4"))
    up = _conv_bn(out, sd, f"{p}.conv5", transposed=True)
    post = F.relu(up + presqu) if presqu is not None else F.relu(up + pre)
    return _conv_bn(post, sd, f"{p}.conv6", transposed=True), pre, post


def _classif(x: torch.Tensor, sd: State, k: int) -> torch.Tensor:
    out = F.relu(_conv_bn(x, sd, f"{AGG}classif{k}.0"))
    return F.conv3d(out, sd[f"{AGG}classif{k}.1.weight"], padding=1)


def aggregate(volume: torch.Tensor, sd: State, max_disp: int) -> list[torch.Tensor]:
    """``AcfAggregator.forward``: full-resolution **scores** ``[cost3, cost2, cost1]``, each ``[B, D, H, W]``."""
    cost0 = F.relu(_conv_bn(volume, sd, f"{AGG}dres0.0"))
    cost0 = F.relu(_conv_bn(cost0, sd, f"{AGG}dres0.1"))
    cost0 = _conv_bn(F.relu(_conv_bn(cost0, sd, f"{AGG}dres1.0")), sd, f"{AGG}dres1.1") + cost0
    out1, pre1, post1 = _hourglass(cost0, sd, "dres2", None, None)
    out1 = out1 + cost0
    out2, pre2, post2 = _hourglass(out1, sd, "dres3", pre1, post1)
    out2 = out2 + cost0
    out3, _, _ = _hourglass(out2, sd, "dres4", pre2, post2)   # pre2: the authors' wiring
    out3 = out3 + cost0
    cost1 = _classif(out1, sd, 1)
    cost2 = _classif(out2, sd, 2) + cost1
    cost3 = _classif(out3, sd, 3) + cost2
    full = [max_disp, 4 * volume.shape[-2], 4 * volume.shape[-1]]
    ups = [F.conv_transpose3d(c, sd[f"{AGG}deconv{k}.weight"], stride=4, padding=2)
           for k, c in ((1, cost1), (2, cost2), (3, cost3))]
    assert all(list(u.shape[2:]) == full for u in ups)
    return [ups[2].squeeze(1), ups[1].squeeze(1), ups[0].squeeze(1)]


def dmb_forward(left: torch.Tensor, right: torch.Tensor, sd: State, pools: Sequence[int] = (64, 32, 16, 8),
                alpha: float = 1.0, beta: float = 1.0) -> dict[str, list[torch.Tensor]]:
    """Eval-mode ``GeneralizedStereoModel`` on normalised images ``[B, 3, H, W]``; lists final output first.

    Returns ``{"disps": [B, H, W] ×3, "confs": [B, H, W] ×3, "variances": [B, H, W] ×3}`` (DMB's results:
    ``disps`` from FasterSoftArgmin, ``confs`` = sigmoid of the CENet, ``variance = α(1 − conf) + β``).
    """
    regression = sd["disp_predictor.disp_regression.weight"]
    max_disp = regression.shape[2]
    volume = cat_fms(features(left, sd, pools), features(right, sd, pools), max_disp // 4)
    scores = aggregate(volume, sd, max_disp)
    disps = [F.conv3d(F.softmax(s, dim=1).unsqueeze(1), regression).squeeze(1).squeeze(1) for s in scores]
    confs = []
    for h, score in enumerate(scores):    # conf_heads[h] reads costs[h]: the final output first
        p = f"cmn.conf_heads.{h}.conf_net"
        hidden = F.relu(_bn(F.conv2d(score, sd[f"{p}.0.0.weight"], padding=1), sd, f"{p}.0.1"))
        confs.append(torch.sigmoid(F.conv2d(hidden, sd[f"{p}.1.weight"])).squeeze(1))
    return {"disps": disps, "confs": confs, "variances": [alpha * (1 - c) + beta for c in confs]}
