"""``train.init_checkpoint``: start a training from the weights of an acfnet checkpoint or a converted PSMNet file."""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Any

from torch import nn

from acfnet.engine.checkpoint import extract_model_state, load_checkpoint, load_model_state
from acfnet.errors import CheckpointError

LOGGER = logging.getLogger(__name__)


def _model_config(model: nn.Module) -> Any:
    """The :class:`acfnet.models.config.ModelConfig` a model was built from, or None (a foreign module)."""
    from acfnet.models.config import ModelConfig

    target = getattr(model, "cfg", None)  # an nn.Module attribute, not a config field
    return target if isinstance(target, ModelConfig) else None


def _warn_if_function_changes(payload: Mapping[str, Any], model: nn.Module, source: str) -> None:
    """Warn (naming each key and both values) where ``model`` would make the imported weights compute something
    else than they were trained for, e.g. PSMNet weights of ``align_corners: true`` in a model with ``false``."""
    from acfnet.models.record import format_value, import_differences, read_model_record

    target = _model_config(model)
    record = read_model_record(payload, source)
    if target is None or record is None:
        return
    differences = import_differences(record, target, s=float(getattr(model, "s", 1.0)),
                                     eps=float(getattr(model, "eps", 1.0)))
    if differences:
        pairs = "; ".join(f"{key}: weights {format_value(a)}, model {format_value(b)}" for key, a, b in differences)
        agree = " ".join(f"{key}={format_value(a)}" for key, a, _ in differences)
        LOGGER.warning(
            "%s: fine-tuning changes what the imported weights compute (%s); they start from a function they were "
            "not trained for. To keep it, set %s (on the command line or in the config)",
            source, pairs, agree,
        )


def load_initial_weights(model: nn.Module, path: str, *, strict: bool = True) -> None:
    """Initialise ``model`` from checkpoint ``path`` (``train.init_checkpoint``): any acfnet checkpoint or a
    converted PSMNet file. ``strict``: every tensor must match (else CheckpointError naming them); not
    strict: tensors of equal name and shape are loaded, the rest keep their initialisation (logged)."""
    from acfnet.models.psmnet_import import CONVERTED_FORMAT, first_few, load_psmnet_into

    source = f"train.init_checkpoint {path}"
    payload = load_checkpoint(path)
    _warn_if_function_changes(payload, model, source)
    target = _model_config(model)
    # The output of convert_psmnet_checkpoint (``python -m acfnet convert-psmnet``)?
    converted = payload.get("format") == CONVERTED_FORMAT and "imported_from" in payload and "model" in payload
    if converted and target is not None and target.backbone == "psmnet":
        # PSMNet weights initialise the backbone one to one, whatever the variant; the upsampling and CENet
        # layers of uniform/adaptive keep their own initialisation.
        report = load_psmnet_into(model, payload["model"], source=source)  # type: ignore[arg-type]
        LOGGER.info("%s: PSMNet backbone loaded (%d tensors, %d negated); %d tensors keep their initialisation",
                    source, len(report.loaded), len(report.negated), len(report.kept_own_init))
        return
    state = extract_model_state(payload, source)
    if strict:
        load_model_state(model, state, source)
        return
    own = model.state_dict()
    usable = {k: v for k, v in state.items() if k in own and tuple(v.shape) == tuple(own[k].shape)}
    if not usable:
        raise CheckpointError(f"{source}: no tensor of the checkpoint fits the model (wrong architecture?)")
    model.load_state_dict(usable, strict=False)
    kept = sorted(set(own) - set(usable))
    LOGGER.warning("%s: loaded %d of %d tensors; %d keep their initialisation (%s)", source, len(usable), len(own),
                   len(kept), first_few(kept, 6))
