"""Import official PSMNet (``stackhourglass``) checkpoints into our models (docs/model.md, "Importing PSMNet").

The official files are ``torch.save({"state_dict": model.state_dict(), ...})`` of an ``nn.DataParallel``
model (layout: ``acfnet/models/psmnet_stackhourglass_state_dict.tsv``, 5,224,768 parameters). Our PSMNet
modules use the official names, so the mapping is one to one::

    module.feature_extraction.<rest>  →  feature_extraction.<rest>
    module.<rest>   (dres*, classif*) →  aggregation.<rest>

with one change of sign: the official network outputs a **score** (``softmax(+score)``), ours a **cost**, so
the last 3D convolution of ``classif1/2/3`` (:data:`SCORE_KEYS`, no bias) is negated; every output being a sum
of those convolutions, our cost is minus their score and the disparity is the same.

:func:`psmnet_baseline_config` reproduces the released model (baseline, trilinear upsampling,
``align_corners=True`` as in the PyTorch 0.4 the weights were trained with); the same weights initialise
uniform / adaptive models (:func:`load_psmnet_into` fills the backbone, the new layers keep their own
initialisation). Command line: ``python -m acfnet convert-psmnet IN.tar OUT.pt [--max-disp 192]``.
"""

from __future__ import annotations

import io
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from acfnet.atomic import atomic_write_bytes
from acfnet.errors import CheckpointError
from acfnet.models.config import ModelConfig
from acfnet.models.record import MODEL_OPTIONS_KEY, model_record
from acfnet.models.stereo import StereoModel, build_model
from acfnet.schema import to_dict

#: the official keys whose tensors are negated (score → cost).
SCORE_KEYS = ("classif1.2.weight", "classif2.2.weight", "classif3.2.weight")
#: format tag of the files written by :func:`convert_psmnet_checkpoint`.
CONVERTED_FORMAT = "acfnet-model"
_WRAPPER_PREFIXES = re.compile(r"^(?:module\.|_orig_mod\.)+")


def psmnet_baseline_config(max_disp: int = 192, **overrides: Any) -> ModelConfig:
    """The config that reproduces the released PSMNet: baseline, trilinear, ``align_corners=True``."""
    cfg = ModelConfig(**{"backbone": "psmnet", "variant": "baseline", "max_disp": max_disp,
                         "upsample": "trilinear", "align_corners": True, **overrides})
    cfg.validate()
    return cfg


def strip_wrapper_prefixes(state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """``state`` with the key prefixes of nn.DataParallel / DistributedDataParallel (``module.``) and
    torch.compile (``_orig_mod.``) removed, in any number and order."""
    return {_WRAPPER_PREFIXES.sub("", key): value for key, value in state.items()}


def _state_dict_of(payload: Any, source: str, *, containers: tuple[str, ...] = ("state_dict", "model"),
                   expected: str = "{'state_dict': {...}} as written by the official PSMNet code, or a plain state "
                                   "dict") -> dict[str, torch.Tensor]:
    """The state dict in ``payload``: under the first of ``containers`` that holds a mapping, else ``payload``
    itself; wrapper prefixes (``module.``) stripped. ``expected`` describes the accepted files in the error."""
    if isinstance(payload, Mapping):
        payload = next((payload[k] for k in containers if isinstance(payload.get(k), Mapping)), payload)
    if not isinstance(payload, Mapping) or not payload or \
            not all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in payload.items()):
        raise CheckpointError(f"{source}: no state dict found (expected {expected})")
    return strip_wrapper_prefixes(payload)


def first_few(items: Sequence[str], limit: int = 8) -> str:
    """The first ``limit`` of ``items``, comma separated, and how many more there are."""
    return ", ".join(items[:limit]) + (f", … ({len(items) - limit} more)" if len(items) > limit else "")


def named_counts(groups: Sequence[tuple[str, Sequence[str]]], limit: int = 8) -> str:
    """``2 missing: a, b; 1 unexpected: c``: each non-empty ``(what, items)`` group counted, :func:`first_few` named."""
    return "; ".join(f"{len(items)} {what}: {first_few(items, limit)}" for what, items in groups if items)


@dataclass
class ImportReport:
    """What :func:`load_psmnet_into` did: tensors loaded, negated, and model tensors it left alone."""

    loaded: list[str] = field(default_factory=list)
    negated: list[str] = field(default_factory=list)
    kept_own_init: list[str] = field(default_factory=list)


def load_psmnet_into(model: StereoModel, state_dict: Mapping[str, Any], source: str = "PSMNet checkpoint"
                     ) -> ImportReport:
    """Load PSMNet weights into ``model``'s ``feature_extraction`` and ``aggregation``; every key must be used.

    ``state_dict``: the official file's content (``{"state_dict": {...}}`` with ``module.`` prefixes, or the
    state dict itself), or a state dict / checkpoint of ours (``aggregation.…`` keys; no negation then).
    ``model``: a PSMNet-backbone :class:`StereoModel` with the official widths (``feature_channels = 32``,
    ``agg_channels = 32``, ``res_blocks = (3, 16, 3, 3)``, four SPP pools) of any variant; ``max_disp`` is
    free (no parameter depends on it). The upsampling and CENet layers keep their initialisation.
    Raises CheckpointError naming the mismatching keys if anything does not map one to one (BatchNorm
    ``num_batches_tracked`` counters, absent from the official files, may be missing: ours are left as they are).
    """
    if model.cfg.backbone != "psmnet":
        raise CheckpointError(f"{source}: PSMNet weights need a model with backbone 'psmnet', got "
                              f"{model.cfg.backbone!r}")
    raw = _state_dict_of(state_dict, source)
    # the official layout has dres*/classif* at top level, ours below aggregation.
    official = any(k.startswith(("dres", "classif")) for k in raw) and not any(k.startswith("aggregation.")
                                                                              for k in raw)
    if official:
        mapped = {k if k.startswith("feature_extraction.") else f"aggregation.{k}": v for k, v in raw.items()}
    else:
        mapped = {k: v for k, v in raw.items() if k.startswith(("feature_extraction.", "aggregation."))}
    from acfnet.engine.checkpoint import describe_state_mismatch

    target = model.state_dict()
    backbone = {k: v for k, v in target.items() if k.startswith(("feature_extraction.", "aggregation."))}
    problem = describe_state_mismatch(backbone, mapped, 6, counters_optional=True)
    if problem is not None:
        raise CheckpointError(
            f"{source}: does not match our PSMNet ({problem}). The model needs the official widths: "
            "model.feature_channels=32, agg_channels=32, res_blocks=[3, 16, 3, 3], four spp_pools"
        )
    report = ImportReport()
    with torch.no_grad():
        for key, value in mapped.items():
            tensor = value.to(dtype=target[key].dtype)
            if official and key.removeprefix("aggregation.") in SCORE_KEYS:
                tensor = -tensor
                report.negated.append(key)
            target[key].copy_(tensor)
            report.loaded.append(key)
    report.kept_own_init = [k for k in target if k not in mapped and not k.endswith("num_batches_tracked")]
    return report


def _load_file(path: Path) -> Any:
    """A foreign checkpoint to convert, read as tensors and plain data only (CheckpointError otherwise)."""
    from acfnet.engine.checkpoint import load_plain_data

    if not path.is_file():
        raise CheckpointError(f"{path}: file not found")
    return load_plain_data(path, fix="Convert the file as its authors released it; a truncated or damaged "
                                     "download is refused the same way, so download it again if in doubt.")


def save_converted(dst: str | os.PathLike[str], model: StereoModel, cfg: ModelConfig, origin: Mapping[str, str]
                   ) -> Path:
    """Write (atomically) a converted file: ``format``, ``version``, ``model``, ``model_options``, ``model_config``
    and the ``origin`` entry that names the source file; returns ``dst``."""
    buffer = io.BytesIO()
    torch.save({"format": CONVERTED_FORMAT, "version": 1, "model": model.state_dict(),
                MODEL_OPTIONS_KEY: model_record(cfg, s=model.s, eps=model.eps), "model_config": to_dict(cfg),
                **origin}, buffer)
    return atomic_write_bytes(dst, buffer.getvalue())


def convert_psmnet_checkpoint(src: str | os.PathLike[str], dst: str | os.PathLike[str], *, max_disp: int = 192
                              ) -> Path:
    """Convert an official PSMNet file to our checkpoint of the baseline model (:func:`save_converted`, with
    ``imported_from: src``); returns ``dst``. ``acfnet.engine.checkpoint.extract_model_state`` and
    :func:`load_psmnet_into` both read it. The record says what the weights need (``model.upsample:
    trilinear``, ``model.align_corners: true``), so ``evaluate`` / ``kitti-submit`` build that model and
    ``train.init_checkpoint`` warns when fine-tuning changes it.
    """
    src_path = Path(src)
    payload = _load_file(src_path)
    cfg = psmnet_baseline_config(max_disp)
    model = build_model(cfg)
    report = load_psmnet_into(model, payload, str(src_path))
    if report.kept_own_init:
        raise CheckpointError(f"{src_path}: the baseline model kept tensors without weights: {report.kept_own_init}")
    return save_converted(dst, model, cfg, {"imported_from": str(src_path)})

