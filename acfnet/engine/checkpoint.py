"""Checkpoints: atomic writes, integrity check, RNG state, model-state matching with clear errors.

File layout of a training run (``<out_dir>/checkpoints/``)::

    step-00001000.pt          a full checkpoint (see below); the last ``keep_last`` are kept
    step-00001000.pt.sha256   its SHA-256 in ``sha256sum`` format (``sha256sum -c`` checks it)
    best.pt (+ .sha256)       the checkpoint with the best validation metric so far

A checkpoint is a ``torch.save``'d dict of plain data and tensors only, so that
``torch.load(path, weights_only=True)`` reads it::

    format: "acfnet-checkpoint", version: 1
    step: int (optimizer steps done), epoch: int, batch_in_epoch: int (batches of `epoch` already used)
    model, optimizer, scheduler: state dicts; scaler: GradScaler state dict or None
    rng: {"python": [...], "numpy": {...}, "torch": ByteTensor, "cuda": [ByteTensor, ...]}
    config: the ExperimentConfig as a plain dict (acfnet.config.to_dict)
    model_options: the model record, what the weights compute beyond their shapes (acfnet.models.record)
    metrics: last validation metrics; best: {"metric", "mode", "value", "step"} or None

Writing: the bytes are produced in memory, hashed, written to a temporary file in the same folder, fsync'd and
renamed over the target (then the folder is fsync'd), and the ``.sha256`` sidecar is written the same way. A
crash leaves either the old file or the new one, never half of one; a file truncated or altered afterwards
fails the hash check (or, without a sidecar, ``torch.load``) and raises :class:`CheckpointError` instead of
being loaded.
"""

from __future__ import annotations

import hashlib
import io
import os
import pickle
import random
import re
import warnings
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from acfnet.atomic import atomic_write_bytes
from acfnet.errors import CheckpointError

CHECKPOINT_FORMAT = "acfnet-checkpoint"
CHECKPOINT_VERSION = 1
SIDECAR_SUFFIX = ".sha256"
_STEP_FILE = re.compile(r"^step-(\d+)\.pt$")
# Prefixes added by nn.DataParallel / DistributedDataParallel ("module.") and torch.compile ("_orig_mod.").
_WRAPPER_PREFIXES = ("module.", "_orig_mod.")


# ----------------------------------------------------------------------------------------------------------
# Atomic file I/O with a SHA-256 sidecar
# ----------------------------------------------------------------------------------------------------------
def sidecar_path(path: str | os.PathLike[str]) -> Path:
    """The ``.sha256`` file that belongs to checkpoint ``path``."""
    return Path(f"{os.fspath(path)}{SIDECAR_SUFFIX}")


def save_checkpoint(path: str | os.PathLike[str], payload: Mapping[str, Any]) -> Path:
    """``torch.save`` ``payload`` to ``path`` atomically and write its SHA-256 sidecar; returns ``path``."""
    buffer = io.BytesIO()
    torch.save(dict(payload), buffer)
    data = buffer.getvalue()
    target = atomic_write_bytes(path, data)
    digest = hashlib.sha256(data).hexdigest()
    atomic_write_bytes(sidecar_path(target), f"{digest}  {target.name}\n".encode())
    return target


def _file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def verify_checkpoint(path: str | os.PathLike[str]) -> bool:
    """Check ``path`` against its sidecar. True if verified, False if there is no sidecar (e.g. an imported
    checkpoint); raises CheckpointError if the file is missing or does not match."""
    target = Path(path)
    if not target.is_file():
        raise CheckpointError(f"{target}: checkpoint not found")
    side = sidecar_path(target)
    if not side.is_file():
        return False
    text = side.read_text(encoding="utf-8", errors="replace").split()
    if not text or not re.fullmatch(r"[0-9a-f]{64}", text[0]):
        raise CheckpointError(f"{side}: malformed SHA-256 sidecar; delete it to load {target.name} unverified")
    actual = _file_sha256(target)
    if actual != text[0]:
        raise CheckpointError(
            f"{target}: checkpoint is corrupt or truncated ({target.stat().st_size} bytes, SHA-256 {actual[:12]}… "
            f"but {side.name} records {text[0][:12]}…); it was not loaded. Use an earlier checkpoint."
        )
    return True


def load_checkpoint(path: str | os.PathLike[str], map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Verify and load a checkpoint with ``torch.load(weights_only=True)``.

    Raises CheckpointError (naming the file and what to do) if it is missing, fails its hash check, cannot be
    unpickled (truncated, not a torch file, or holding objects other than plain data and tensors), or is not
    a dict.
    """
    target = Path(path)
    verify_checkpoint(target)
    try:
        payload = torch.load(target, map_location=map_location, weights_only=True)
    except (RuntimeError, EOFError, OSError, pickle.UnpicklingError, zipfile.BadZipFile, ValueError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(
            f"{target}: cannot read the checkpoint (truncated, not a torch file, or it holds objects other than "
            f"tensors and plain data): {first}"
        ) from None
    if not isinstance(payload, dict):
        raise CheckpointError(f"{target}: expected a dict checkpoint, found {type(payload).__name__}")
    return payload


# ----------------------------------------------------------------------------------------------------------
# Run folders: step files, keep-last-K, latest valid
# ----------------------------------------------------------------------------------------------------------
def step_checkpoint_name(step: int) -> str:
    """File name of the checkpoint after ``step`` optimizer steps."""
    return f"step-{step:08d}.pt"


def list_step_checkpoints(folder: str | os.PathLike[str]) -> list[tuple[int, Path]]:
    """``(step, path)`` of the step checkpoints in ``folder``, oldest first."""
    root = Path(folder)
    if not root.is_dir():
        return []
    found = []
    for child in root.iterdir():
        match = _STEP_FILE.match(child.name)
        if match and child.is_file():
            found.append((int(match.group(1)), child))
    return sorted(found)


def latest_valid_checkpoint(folder: str | os.PathLike[str]) -> tuple[Path, dict[str, Any]] | None:
    """The newest step checkpoint of ``folder`` that verifies and loads, or None.

    A corrupt newer file is skipped with a warning naming it (it is never loaded).
    """
    for _, path in reversed(list_step_checkpoints(folder)):
        try:
            return path, load_checkpoint(path)
        except CheckpointError as exc:
            warnings.warn(f"skipping unusable checkpoint: {exc}", RuntimeWarning, stacklevel=2)
    return None


def prune_step_checkpoints(folder: str | os.PathLike[str], keep_last: int) -> list[Path]:
    """Delete all but the newest ``keep_last`` step checkpoints (and their sidecars); returns the deleted."""
    removed = []
    checkpoints = list_step_checkpoints(folder)
    for _, path in checkpoints[: max(0, len(checkpoints) - keep_last)]:
        path.unlink(missing_ok=True)
        sidecar_path(path).unlink(missing_ok=True)
        removed.append(path)
    return removed


# ----------------------------------------------------------------------------------------------------------
# RNG state (python, numpy, torch CPU, CUDA) as weights_only-loadable data
# ----------------------------------------------------------------------------------------------------------
def capture_rng_state() -> dict[str, Any]:
    """The state of every global RNG, as lists / ints / tensors (loadable with ``weights_only=True``)."""
    version, internal, gauss = random.getstate()
    key, pos_array, pos, has_gauss, cached = np.random.get_state(legacy=True)  # noqa: NPY002 (the global RNG)
    state: dict[str, Any] = {
        "python": {"version": version, "state": list(internal), "gauss": gauss},
        "numpy": {
            "key": key,
            "state": torch.from_numpy(np.asarray(pos_array, dtype=np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached),
        },
        "torch": torch.get_rng_state(),
        "cuda": [],
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: Mapping[str, Any]) -> None:
    """Restore what :func:`capture_rng_state` captured."""
    py = state["python"]
    random.setstate((py["version"], tuple(py["state"]), py["gauss"]))
    npy = state["numpy"]
    np.random.set_state(  # noqa: NPY002 (the global RNG)
        (npy["key"], npy["state"].numpy().astype(np.uint32), npy["pos"], npy["has_gauss"], npy["cached_gaussian"])
    )
    torch.set_rng_state(state["torch"])
    cuda_states = state.get("cuda") or []
    if cuda_states and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(list(cuda_states)[: torch.cuda.device_count()])


# ----------------------------------------------------------------------------------------------------------
# Model state: extraction, matching, loading with named mismatches
# ----------------------------------------------------------------------------------------------------------
def extract_model_state(payload: Mapping[str, Any], source: str = "checkpoint") -> dict[str, torch.Tensor]:
    """The model state dict of a checkpoint: ``payload["model"]`` (ours), ``payload["state_dict"]`` (PSMNet
    style) or the payload itself; wrapper prefixes (``module.``, ``_orig_mod.``) are stripped."""
    state = payload.get("model", payload.get("state_dict", payload))
    if not isinstance(state, Mapping) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f"{source}: no model state dict found (expected a 'model' or 'state_dict' entry)")
    cleaned = {}
    for key, value in state.items():
        for prefix in _WRAPPER_PREFIXES:
            while key.startswith(prefix):
                key = key[len(prefix) :]
        cleaned[key] = value
    return cleaned


def describe_state_mismatch(
    expected: Mapping[str, torch.Tensor], found: Mapping[str, torch.Tensor], limit: int = 8
) -> str | None:
    """A one-paragraph description of how state dict ``found`` differs from ``expected``, or None if it fits.

    Names missing keys, unexpected keys and shape-mismatched tensors (``name: checkpoint [..] vs model [..]``),
    at most ``limit`` of each.
    """
    missing = [k for k in expected if k not in found]
    unexpected = [k for k in found if k not in expected]
    shapes = [
        f"{k}: checkpoint {list(found[k].shape)} vs model {list(expected[k].shape)}"
        for k in expected
        if k in found and tuple(found[k].shape) != tuple(expected[k].shape)
    ]
    if not (missing or unexpected or shapes):
        return None

    def part(title: str, items: list[str]) -> str:
        more = f", … ({len(items) - limit} more)" if len(items) > limit else ""
        return f"{len(items)} {title}: {', '.join(items[:limit])}{more}"

    parts = [
        part(title, items)
        for title, items in (
            ("missing in the checkpoint", missing),
            ("unexpected in the checkpoint", unexpected),
            ("with a different shape", shapes),
        )
        if items
    ]
    return "; ".join(parts)


def load_model_state(model: torch.nn.Module, state: Mapping[str, torch.Tensor], source: str) -> None:
    """``model.load_state_dict(state, strict=True)`` raising CheckpointError that names mismatching tensors."""
    expected = model.state_dict()
    problem = describe_state_mismatch(expected, state)
    if problem is not None:
        raise CheckpointError(
            f"{source}: the checkpoint does not match the model architecture ({problem}). Is it from another "
            "model / variant / max_disp? Use the config it was trained with."
        )
    model.load_state_dict(dict(state), strict=True)
