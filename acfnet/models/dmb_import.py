"""Import the authors' AcfNet checkpoints (DenseMatchingBenchmark, "DMB") into our adaptive model.

The files are mmcv checkpoints ``{"meta": {...}, "state_dict": {...}, ["optimizer": {...}]}`` of DMB's
``GeneralizedStereoModel`` (548 tensors at D = 192; layout in ``tests/models/data/dmb_acfnet_adaptive_state_dict.tsv``).
Their network is ours with five differences that the conversion absorbs (table and key mapping: ``docs/model.md``,
"The authors' AcfNet code"):

1. **Score, not cost**: the last 3D convolution of ``classif1/2/3`` and the first CENet convolution are negated.
2. **Third hourglass** ``dres4(out2, pre2, post2)``: ``model.hourglass3_presqu=pre2``.
3. **Biases before BatchNorm** (nine convolutions): ``BN(conv(x) + b)`` with running mean ``μ`` is ``BN(conv(x))``
   with running mean ``μ − b``, so each bias is folded into the running mean.
4. **CENet** ``D//3`` wide without the last bias: ``model.cenet_channels``, ``model.cenet_bias=false``; their
   ``σ = α(1 − f) + β``, ``α = β = 1``, is Eq. 5 with ``loss.s = loss.eps = 1``.
5. **SPP upsampling** with ``align_corners=True``: ``model.align_corners=true``.

Keys map by :data:`_RULES`; ``max_disp`` and the widths are read from the tensors. A file without ``cmn`` tensors
(DMB's uniform AcfNet) becomes our uniform variant.

Command line: ``python -m acfnet convert-dmb SRC DST`` (or ``python -m acfnet.models.dmb_import``).
"""

from __future__ import annotations

import os
import re
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from acfnet.errors import CheckpointError, ConfigError
from acfnet.models.config import ModelConfig
from acfnet.models.psmnet_import import _load_file, first_few, named_counts, save_converted, strip_wrapper_prefixes
from acfnet.models.psmnet_import import _state_dict_of as _psmnet_state_dict_of
from acfnet.models.stereo import StereoModel, build_model

#: SPP pool sizes of the authors' backbone (hard-coded there; pools carry no tensors).
DMB_SPP_POOLS = (64, 32, 16, 8)
#: DMB keys (``module.`` stripped) whose tensors are negated (score → cost).
NEGATED = re.compile(r"^(cost_processor\.aggregator\.classif[123]\.1\.weight"
                     r"|cmn\.conf_heads\.\d+\.conf_net\.0\.0\.weight)$")
#: the soft argmin's constant weight ``[1, 1, D, 1, 1]`` = 0 … D−1.
DISP_REGRESSION = "disp_predictor.disp_regression.weight"

#: payload key naming the converted DMB file (deliberately not convert-psmnet's ``imported_from``).
CONVERTED_FROM_KEY = "converted_from_dmb"

_AGG = "cost_processor.aggregator."
_AGG_RE = re.escape(_AGG)

#: (pattern on the DMB key, our key: a ``Match.expand`` template, or a function of the match where an index
#: changes); the first match wins.
_RULES: tuple[tuple[re.Pattern[str], str | Callable[[re.Match[str]], str]], ...] = tuple(
    (re.compile(pattern), build) for pattern, build in (
        (r"^backbone\.firstconv\.(\d+)\.(.+)$", lambda m: f"feature_extraction.firstconv.{2 * int(m[1])}.{m[2]}"),
        (r"^backbone\.(layer\d+\.\d+)\.conv1\.(.+)$", r"feature_extraction.\1.conv1.0.\2"),
        (r"^backbone\.lastconv\.1\.weight$", "feature_extraction.lastconv.2.weight"),
        (r"^backbone\.((layer\d+|branch\d+|lastconv\.0)\..+)$", r"feature_extraction.\1"),
        (rf"^{_AGG_RE}(dres[01])\.(\d+)\.(.+)$", lambda m: f"aggregation.{m[1]}.{2 * int(m[2])}.{m[3]}"),
        (rf"^{_AGG_RE}(dres[234]\.conv[134])\.(.+)$", r"aggregation.\1.0.\2"),
        (rf"^{_AGG_RE}(dres[234]\.conv[256]\..+)$", r"aggregation.\1"),
        (rf"^{_AGG_RE}(classif[123])\.1\.weight$", r"aggregation.\1.2.weight"),
        (rf"^{_AGG_RE}(classif[123]\.0\..+)$", r"aggregation.\1"),
        (rf"^{_AGG_RE}deconv([123])\.weight$", lambda m: f"upsample.{int(m[1]) - 1}.weight"),
        (r"^cmn\.conf_heads\.([012])\.conf_net\.0\.0\.weight$", lambda m: f"cenet.{2 - int(m[1])}.conv1.weight"),
        (r"^cmn\.conf_heads\.([012])\.conf_net\.0\.1\.(.+)$", lambda m: f"cenet.{2 - int(m[1])}.bn.{m[2]}"),
        (r"^cmn\.conf_heads\.([012])\.conf_net\.1\.weight$", lambda m: f"cenet.{2 - int(m[1])}.conv2.weight"),
    )
)
#: a convolution bias that feeds a BatchNorm: ``<seq>.0.bias`` with the BN at ``<seq>.1``.
_BIAS_BEFORE_BN = re.compile(r"^(?P<seq>.+)\.0\.bias$")


def dmb_to_ours(key: str) -> str | None:
    """Our key for a DMB key (``module.`` already stripped), or None if no rule maps it (docs/model.md)."""
    for pattern, build in _RULES:
        if match := pattern.match(key):
            return match.expand(build) if isinstance(build, str) else build(match)
    return None


def dmb_hint(payload: Any) -> str:
    """A sentence for errors on a checkpoint that is a raw DMB file (a state dict or mmcv payload, with
    ``backbone.…`` and ``cost_processor.…`` keys), else ``""``."""
    state = payload.get("state_dict", payload) if isinstance(payload, Mapping) else None
    if not isinstance(state, Mapping) or not all(isinstance(k, str) for k in state):
        return ""
    keys = list(strip_wrapper_prefixes(state))
    if any(k.startswith("backbone.") for k in keys) and any(k.startswith("cost_processor.") for k in keys):
        return (" It is a DenseMatchingBenchmark checkpoint (the authors' AcfNet code): convert it first with "
                "`python -m acfnet convert-dmb SRC DST` and use DST.")
    return ""


def _state_dict_of(payload: Any, source: str) -> dict[str, torch.Tensor]:
    """The state dict of an mmcv checkpoint ``{"meta", "state_dict", ["optimizer"]}`` or of a bare state dict."""
    return _psmnet_state_dict_of(payload, source, containers=("state_dict",), expected=(
        "an mmcv checkpoint {'meta': ..., 'state_dict': {...}} as DenseMatchingBenchmark writes, or a state dict"))


def dmb_config(payload: Mapping[str, Any], source: str = "DMB checkpoint", *,
               spp_pools: Sequence[int] | None = None) -> ModelConfig:
    """Our :class:`ModelConfig` for a DMB AcfNet file's content: D and widths read from its tensors, the authors'
    semantics.

    ``spp_pools``: the SPP pool sizes (no tensors; default the authors' 64, 32, 16, 8). Smaller pools run
    small test images, but the model is then not the authors' one.
    """
    raw = _state_dict_of(payload, source)

    def shape(key: str) -> tuple[int, ...]:
        if key not in raw:
            raise CheckpointError(
                f"{source}: not an AcfNet checkpoint of DenseMatchingBenchmark: tensor {key} is missing (found "
                f"{len(raw)} tensors, e.g. {first_few(sorted(raw), 4)})")
        return tuple(raw[key].shape)

    regression = shape(DISP_REGRESSION)
    if len(regression) != 5 or regression[:2] != (1, 1) or regression[3:] != (1, 1):
        raise CheckpointError(f"{source}: {DISP_REGRESSION} has shape {list(regression)}, expected [1, 1, D, 1, 1]")
    max_disp = regression[2]
    adaptive = any(k.startswith("cmn.") for k in raw)
    cenet_channels = 48
    if adaptive:
        cenet = shape("cmn.conf_heads.0.conf_net.0.0.weight")
        if cenet[1] != max_disp:
            raise CheckpointError(f"{source}: the CENet reads {cenet[1]} disparities (cmn.conf_heads.0.conf_net.0.0."
                                  f"weight {list(cenet)}) but {DISP_REGRESSION} has {max_disp}")
        cenet_channels = cenet[0]
    blocks = [len({int(m[1]) for k in raw if (m := re.match(rf"^backbone\.layer{layer}\.(\d+)\.", k))})
              for layer in range(1, 5)]
    branches = len({k.split(".")[1] for k in raw if re.match(r"^backbone\.branch\d+\.", k)})
    pools = tuple(spp_pools) if spp_pools is not None else DMB_SPP_POOLS
    if branches != len(pools):
        raise CheckpointError(f"{source}: the file has {branches} SPP branches (backbone.branch*), the pools "
                              f"{list(pools)} {len(pools)}; pass spp_pools with one size per branch")
    values: dict[str, Any] = {
        "backbone": "psmnet", "variant": "adaptive" if adaptive else "uniform", "max_disp": max_disp,
        "feature_channels": shape("backbone.firstconv.0.0.weight")[0],
        "agg_channels": shape(f"{_AGG}dres0.0.0.weight")[0],
        "cenet_channels": cenet_channels, "cenet_bias": False, "hourglass3_presqu": "pre2",
        "spp_pools": pools, "res_blocks": tuple(blocks), "upsample": "deconv", "align_corners": True,
    }
    try:
        cfg = ModelConfig(**values)
        cfg.validate()
    except ConfigError as exc:
        raise CheckpointError(f"{source}: the tensors describe a model we cannot build: {exc}") from None
    return cfg


@dataclass
class DmbImportReport:
    """What :func:`load_dmb_into` did, by DMB key: copied (to our key), negated, biases folded, checked."""

    loaded: dict[str, str] = field(default_factory=dict)
    negated: list[str] = field(default_factory=list)
    folded: list[str] = field(default_factory=list)
    checked: list[str] = field(default_factory=list)


def _ours_of(raw: Mapping[str, torch.Tensor], target: Mapping[str, torch.Tensor]
             ) -> tuple[dict[str, tuple[str, torch.Tensor]], dict[str, str], list[str]]:
    """(our key → (DMB key, tensor), DMB bias key → our running-mean key, DMB keys that fit nowhere)."""
    mapped: dict[str, tuple[str, torch.Tensor]] = {}
    folds: dict[str, str] = {}
    unused: list[str] = []
    for key, tensor in raw.items():
        if key == DISP_REGRESSION:
            continue
        ours = dmb_to_ours(key)
        bias = _BIAS_BEFORE_BN.match(key)
        if ours is not None and ours not in target and bias is not None:
            mean = dmb_to_ours(f"{bias['seq']}.1.running_mean")
            weight = raw.get(f"{bias['seq']}.0.weight")
            if mean in target and weight is not None and weight.dim() >= 4:
                folds[key] = mean
                continue
        if ours is None or ours in mapped:
            unused.append(key)
        else:
            mapped[ours] = (key, tensor)
    return mapped, folds, unused


def load_dmb_into(model: StereoModel, payload: Mapping[str, Any], source: str = "DMB checkpoint"
                  ) -> DmbImportReport:
    """Load a DMB AcfNet state dict (or mmcv checkpoint) into ``model``; every tensor must be used.

    ``model``: a PSMNet-backbone :class:`StereoModel` built from :func:`dmb_config` of the same file (the
    uniform or adaptive variant, learned upsampling, ``hourglass3_presqu=pre2``, ``cenet_bias=false``).
    After loading, ``model.state_dict()`` is complete (strict); in eval mode the model's disparity equals
    the authors' forward. Raises CheckpointError naming the DMB tensors that fit nowhere, our tensors the
    file lacks, and shape mismatches.
    """
    raw = _state_dict_of(payload, source)
    target = model.state_dict()
    mapped, folds, unused = _ours_of(raw, target)
    unexpected = sorted(unused + [dmb for ours, (dmb, _) in mapped.items() if ours not in target])
    missing = sorted(k for k in target if k not in mapped and not k.endswith("num_batches_tracked"))
    shapes = sorted(f"{dmb}: file {list(v.shape)} vs model {list(target[ours].shape)} ({ours})"
                    for ours, (dmb, v) in mapped.items() if ours in target and v.shape != target[ours].shape)
    shapes += sorted(f"{dmb}: file {list(raw[dmb].shape)} vs BatchNorm {list(target[mean].shape)} ({mean})"
                     for dmb, mean in folds.items() if raw[dmb].shape != target[mean].shape)
    expected_disp = torch.arange(model.max_disp, dtype=torch.float64)
    regression = raw.get(DISP_REGRESSION)
    if regression is None or regression.numel() != model.max_disp or \
            not torch.equal(regression.double().flatten(), expected_disp):
        shapes.append(f"{DISP_REGRESSION}: must be 0, 1, …, {model.max_disp - 1} (start_disp 0, dilation 1)")
    if unexpected or missing or shapes:
        parts = named_counts((("tensors of the file that fit no tensor of our AcfNet", unexpected),
                              ("tensors of our AcfNet missing in the file", missing), ("mismatches", shapes)))
        raise CheckpointError(f"{source}: not the authors' AcfNet as DenseMatchingBenchmark writes it "
                              f"({parts}). convert-dmb reads GeneralizedStereoModel checkpoints of "
                              "configs/AcfNet (PSMNet backbone, AcfNet aggregator, cmn); for official PSMNet "
                              "files use convert-psmnet")
    report = DmbImportReport(checked=[DISP_REGRESSION])
    with torch.no_grad():
        for ours, (dmb, value) in mapped.items():
            tensor = value.to(dtype=target[ours].dtype)
            if NEGATED.match(dmb):
                tensor = -tensor
                report.negated.append(dmb)
            target[ours].copy_(tensor)
            report.loaded[dmb] = ours
        for dmb, mean in folds.items():
            target[mean].sub_(raw[dmb].to(dtype=target[mean].dtype))
            report.folded.append(dmb)
    return report


def convert_dmb_checkpoint(src: str | os.PathLike[str], dst: str | os.PathLike[str], *, s: float = 1.0,
                           eps: float = 1.0, spp_pools: Sequence[int] | None = None) -> Path:
    """Convert a DMB AcfNet checkpoint to our checkpoint of the same model; returns ``dst``.

    Reads ``src`` with ``torch.load(weights_only=True)`` (mmcv's ``meta`` is plain data: docs/model.md) and
    writes it with :func:`~acfnet.models.psmnet_import.save_converted` and ``converted_from_dmb: src``: ``predict``,
    ``evaluate``, ``kitti-submit`` build the recorded model, and ``train.init_checkpoint`` loads every tensor
    as from a checkpoint of ours (the file has no ``imported_from`` entry, which marks ``convert-psmnet``'s
    files, whose weights fill only the backbone of the model being trained). ``s``, ``eps``: the σ of Eq. 5
    (DMB's ``cmn.alpha`` / ``cmn.beta``, 1 and 1 in both released configs).
    """
    src_path = Path(src)
    payload = _load_file(src_path)
    cfg = dmb_config(payload, str(src_path), spp_pools=spp_pools)
    model = build_model(cfg, s=s, eps=eps)
    load_dmb_into(model, payload, str(src_path))
    return save_converted(dst, model, cfg, {CONVERTED_FROM_KEY: str(src_path)})


def describe(converted: str | os.PathLike[str]) -> str:
    """One line naming the model options recorded in a converted file (the command line's message)."""
    cfg = torch.load(converted, map_location="cpu", weights_only=True)["model_config"]
    return (f"AcfNet {cfg['variant']}, max_disp={cfg['max_disp']}, cenet_channels={cfg['cenet_channels']}, "
            f"model.hourglass3_presqu={cfg['hourglass3_presqu']}, model.cenet_bias=false, "
            "model.align_corners=true, recorded in the file")


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m acfnet.models.dmb_import SRC DST``: the same as ``python -m acfnet convert-dmb SRC DST``."""
    from acfnet.__main__ import main as acfnet_main

    return acfnet_main(["convert-dmb", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    raise SystemExit(main())
