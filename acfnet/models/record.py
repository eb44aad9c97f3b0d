"""The model record of a checkpoint: the options that define what its weights compute, beyond their shapes.

A state dict only fixes tensor shapes; ``align_corners``, ``upsample``, the values of ``spp_pools``,
``max_disp``, ``hourglass3_presqu``, ``cenet_bias`` and the adaptive variant's ``s`` / ``ε`` (Eq. 5,
``σ = s(1 − f) + ε``) change the function of the same tensors, so weights loaded under other values run and
report wrong numbers. Every checkpoint we write carries
``model_options = {"version": 1, "options": {"model.backbone": ..., ...}}`` (dotted config keys:
:func:`model_options` says which), older ones are read by :func:`read_model_record`, and every command that
scores a checkpoint builds its model with :func:`resolve_model` (a disagreeing config is refused unless the
key was given on the command line). The rules, with an example error: docs/training.md, "A checkpoint carries
its model".
"""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Collection, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from acfnet.errors import CheckpointError, ConfigError
from acfnet.models.config import ModelConfig

LOGGER = logging.getLogger(__name__)

__all__ = [
    "MODEL_OPTIONS_KEY",
    "RUNTIME_FIELDS",
    "ModelRecord",
    "ResolvedModel",
    "import_differences",
    "is_overridden",
    "model_options",
    "model_record",
    "overridden_keys",
    "read_model_record",
    "record_for",
    "resolve_model",
]

#: payload key of the record in every checkpoint we write.
MODEL_OPTIONS_KEY = "model_options"
#: version of the record's layout.
RECORD_VERSION = 1
#: ``ModelConfig`` fields that change how the model runs, never what it computes (not recorded).
RUNTIME_FIELDS = ("channels_last", "inference_chunk_rows", "compile", "compile_mode", "cudnn_benchmark")
#: fields only the PSMNet backbone uses, only GC-Net uses, only the adaptive variant (CENet) uses.
PSMNET_FIELDS = ("spp_pools", "res_blocks", "hourglass3_presqu")
GCNET_FIELDS = ("gcnet_res_blocks",)
ADAPTIVE_FIELDS = ("cenet_channels", "cenet_bias")
#: recorded keys that fine-tuning changes on purpose: they select new heads (variant, upsampling layer) or the
#: disparity range, and leave what the imported trunk computes alone (``import_differences`` ignores them).
HEAD_KEYS = ("model.variant", "model.upsample", "model.max_disp")


def _config_options(model_cfg: ModelConfig, s: float, eps: float) -> dict[str, Any]:
    """Every recordable option of ``model_cfg`` whether its model uses it or not (for comparisons), tuples as
    lists (the plain values of a record)."""
    values = {f"model.{f.name}": list(value) if isinstance(value := getattr(model_cfg, f.name), tuple) else value
              for f in dataclasses.fields(model_cfg) if f.name not in RUNTIME_FIELDS}
    values["model.upsample"] = model_cfg.upsample_mode
    values["loss.s"], values["loss.eps"] = float(s), float(eps)
    return values


def model_options(model_cfg: ModelConfig, *, s: float, eps: float) -> dict[str, Any]:
    """The record's options of ``model_cfg`` (dotted key → plain value): those its model uses (the module
    docstring)."""
    unused = {*(PSMNET_FIELDS if model_cfg.backbone != "psmnet" else ()),
              *(GCNET_FIELDS if model_cfg.backbone != "gcnet" else ()),
              *(() if model_cfg.has_cenet else (*ADAPTIVE_FIELDS, "s", "eps"))}
    if model_cfg.backbone != "psmnet" and model_cfg.upsample_mode != "trilinear":
        unused.add("align_corners")
    return {key: value for key, value in _config_options(model_cfg, s, eps).items()
            if key.split(".", 1)[1] not in unused}


def model_record(model_cfg: ModelConfig, *, s: float, eps: float) -> dict[str, Any]:
    """The ``model_options`` payload entry: ``{"version": 1, "options": model_options(...)}``."""
    return {"version": RECORD_VERSION, "options": model_options(model_cfg, s=s, eps=eps)}


def record_for(model: Any, cfg: Any = None) -> dict[str, Any] | None:
    """The record of ``model`` (a :class:`~acfnet.models.stereo.StereoModel`: its ``cfg``, ``s``, ``eps``), else of
    ``cfg``'s ``model`` / ``loss`` sections; None when neither describes a stereo model (a test's stand-in)."""
    candidates = ((getattr(model, "cfg", None), model), (getattr(cfg, "model", None), getattr(cfg, "loss", None)))
    for model_cfg, sigma in candidates:  # sigma: what holds Eq. 5's s and eps
        if isinstance(model_cfg, ModelConfig):
            return model_record(model_cfg, s=float(getattr(sigma, "s", 1.0)), eps=float(getattr(sigma, "eps", 1.0)))
    return None


# ---------------------------------------------------------------------------- Reading a checkpoint's record
@dataclass
class ModelRecord:
    """The model a checkpoint's weights belong to.

    ``model_config``: the recorded architecture (runtime fields at their defaults); ``s`` / ``eps``: Eq. 5
    (1, 1 where not recorded: only the adaptive variant uses them); ``options``: :func:`model_options` of it;
    ``origin``: which payload entry it came from (``model_options``, ``config`` or ``model_config``).
    """

    model_config: ModelConfig
    s: float
    eps: float
    origin: str
    options: dict[str, Any] = field(init=False)

    def __post_init__(self) -> None:
        self.options = model_options(self.model_config, s=self.s, eps=self.eps)


def _model_config_from(values: Mapping[str, Any], where: str) -> ModelConfig:
    from acfnet.config import from_dict

    names = {f.name for f in dataclasses.fields(ModelConfig)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise CheckpointError(
            f"{where}: unknown model option(s) {', '.join(unknown)}: the checkpoint was written by another version "
            "of acfnet; use that version"
        )
    try:
        return from_dict(ModelConfig, dict(values), source=where)
    except ConfigError as exc:
        raise CheckpointError(f"{where}: the recorded model options are invalid: {exc}") from None


def read_model_record(payload: Mapping[str, Any], checkpoint: str) -> ModelRecord | None:
    """The record of checkpoint ``payload`` (file ``checkpoint``, for messages), or None if it has none.

    Looks at ``model_options`` (current), then the stored training ``config``, then ``model_config`` (converted
    PSMNet files before the record existed). Raises CheckpointError for an unreadable record.
    """
    entry, config = payload.get(MODEL_OPTIONS_KEY), payload.get("config")
    if isinstance(entry, Mapping):
        origin, where = MODEL_OPTIONS_KEY, f"{checkpoint} ({MODEL_OPTIONS_KEY})"
        version, options = entry.get("version"), entry.get("options")
        if version != RECORD_VERSION or not isinstance(options, Mapping):
            raise CheckpointError(
                f"{where}: unsupported model record (version {version!r}; this acfnet reads version "
                f"{RECORD_VERSION}); use the acfnet version that wrote the checkpoint"
            )
        model_values = {k.split(".", 1)[1]: v for k, v in options.items() if k.startswith("model.")}
        loss = {k.split(".", 1)[1]: v for k, v in options.items() if k.startswith("loss.")}
    elif isinstance(config, Mapping) and isinstance(config.get("model"), Mapping):
        origin, where, model_values = "config", f"{checkpoint} (config.model)", config["model"]
        loss = config.get("loss") if isinstance(config.get("loss"), Mapping) else {}
    elif isinstance(payload.get("model_config"), Mapping):
        origin, where, model_values, loss = "model_config", f"{checkpoint} (model_config)", payload["model_config"], {}
    else:
        return None
    return ModelRecord(_model_config_from(model_values, where), s=float(loss.get("s", 1.0)),
                       eps=float(loss.get("eps", 1.0)), origin=origin)


# ----------------------------------------------------------------------------------- Command-line overrides
def overridden_keys(overrides: Iterable[str]) -> frozenset[str]:
    """The dotted keys set by command-line overrides (``["model.align_corners=true"]`` → that key)."""
    from acfnet.config import parse_override

    return frozenset(".".join(parse_override(text)[0]) for text in overrides)


def is_overridden(key: str, overridden: Collection[str]) -> bool:
    """Whether ``key`` or a section above it (``model={...}``) was given on the command line."""
    parts = key.split(".")
    return any(".".join(parts[:n]) in overridden for n in range(1, len(parts) + 1))


# -------------------------------------------------------- Building the model of a checkpoint under a config
def format_value(value: Any) -> str:
    """A value as one would type it in a ``key=value`` override (``true``, ``[8, 4]``, ``trilinear``)."""
    return value if isinstance(value, str) else json.dumps(value)


@dataclass
class ResolvedModel:
    """What to build for a checkpoint: ``model_config`` (the record's options, the config's runtime fields and
    the command line's overrides), Eq. 5's ``s`` / ``eps``, the record (None: the checkpoint has none) and
    ``overridden``: ``(key, checkpoint value, value used)`` for each recorded option the command line changed."""

    model_config: ModelConfig
    s: float
    eps: float
    record: ModelRecord | None
    overridden: list[tuple[str, Any, Any]]


def resolve_model(
    record: ModelRecord | None,
    model_cfg: ModelConfig,
    *,
    s: float,
    eps: float,
    overridden: Collection[str] = (),
    checkpoint: str = "checkpoint",
    config_name: str = "the config",
) -> ResolvedModel:
    """The model to build for a checkpoint with record ``record`` under a config (``model_cfg``, ``s``, ``eps``).

    ``overridden``: dotted keys the user gave on the command line (:func:`overridden_keys`); their values win
    over the record (logged as a warning). Any other disagreement raises ConfigError naming every key with
    both values and the fix. ``record=None`` (a checkpoint without one) builds ``model_cfg`` with a warning.
    """
    if record is None:
        LOGGER.warning(
            "%s records no model options (no %r, 'config' or 'model_config' entry): the model is built from the "
            "model section of %s, and options that change no tensor shape (model.align_corners, model.upsample, "
            "model.max_disp, loss.s, loss.eps) cannot be checked against the weights",
            checkpoint, MODEL_OPTIONS_KEY, config_name,
        )
        return ResolvedModel(model_cfg, float(s), float(eps), None, [])
    ours = _config_options(model_cfg, s, eps)
    differing = [(key, recorded, ours[key]) for key, recorded in record.options.items() if ours[key] != recorded]
    used = [item for item in differing if is_overridden(item[0], overridden)]
    conflicts = [item for item in differing if not is_overridden(item[0], overridden)]
    if conflicts:
        keys = ", ".join(key for key, _, _ in conflicts)
        pairs = "; ".join(f"{k}: checkpoint {format_value(a)}, config {format_value(b)}" for k, a, b in conflicts)
        agree = " ".join(f"{k}={format_value(a)}" for k, a, _ in conflicts)
        theirs = " ".join(f"{k}={format_value(b)}" for k, _, b in conflicts)
        raise ConfigError(
            keys,
            f"{checkpoint} was trained with other model options than {config_name} sets ({pairs}). The weights "
            f"would load and compute something else, so the checkpoint was not used. Fix: add `{agree}` to the "
            f"command line (or set these values in the config); to run the weights under the config's values on "
            f"purpose, give those on the command line instead (`{theirs}`)",
        )
    for key, recorded, value in used:
        LOGGER.warning(
            "%s: %s=%s from the command line replaces the checkpoint's %s (the weights were trained with it)",
            checkpoint, key, format_value(value), format_value(recorded),
        )
    # (recorded lists become the config's tuples in ModelConfig.__post_init__)
    built = dataclasses.replace(model_cfg, **{key.split(".", 1)[1]: recorded for key, recorded in record.options.items()
                                              if key.startswith("model.") and not is_overridden(key, overridden)})
    built.validate()
    out_s = s if is_overridden("loss.s", overridden) or "loss.s" not in record.options else record.s
    out_eps = eps if is_overridden("loss.eps", overridden) or "loss.eps" not in record.options else record.eps
    return ResolvedModel(built, float(out_s), float(out_eps), record, used)


def import_differences(imported: ModelRecord, target_cfg: ModelConfig, *, s: float, eps: float
                       ) -> list[tuple[str, Any, Any]]:
    """``(key, imported value, target value)`` for each option under which the imported weights would compute
    something else in the target model (``train.init_checkpoint``): the options both records hold, except
    :data:`HEAD_KEYS`. Adaptive-only options (``cenet_channels``, ``loss.s``, ``loss.eps``) count only when both
    are adaptive, since only then the CENet's weights are imported."""
    target = model_options(target_cfg, s=s, eps=eps)
    return [(key, value, target[key]) for key, value in imported.options.items()
            if key in target and key not in HEAD_KEYS and target[key] != value]
