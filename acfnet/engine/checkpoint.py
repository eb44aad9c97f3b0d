"""Checkpoints: atomic writes, integrity check, RNG state, model-state matching with clear errors.

A run's ``<out_dir>/checkpoints/`` holds ``step-00001000.pt`` (the last ``keep_last``) and ``best.pt`` (the best
validation metric so far), each with a ``.sha256`` sidecar in ``sha256sum`` format. A checkpoint is a
``torch.save``'d dict of plain data and tensors (``Trainer._payload``), read only with
``torch.load(weights_only=True)`` after its sidecar's SHA-256 (without one: every zip member's CRC-32) is
verified; a file that needs anything else is refused, and our message never suggests a way around that. Its
keys, the crash-safe order of file and sidecar, and why: docs/training.md, "Checkpoints and resume".
"""

from __future__ import annotations

import hashlib
import io
import os
import pickle
import random
import re
import struct
import warnings
import zipfile
import zlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from acfnet.atomic import atomic_write_bytes, remove_durably
from acfnet.errors import CheckpointError

CHECKPOINT_FORMAT = "acfnet-checkpoint"
CHECKPOINT_VERSION = 1
SIDECAR_SUFFIX = ".sha256"
_STEP_FILE = re.compile(r"^step-(\d+)\.pt$")
#: The files the trainer writes into a checkpoint folder (step files, best.pt, their sidecars): the pattern
#: :func:`acfnet.atomic.remove_stale_temp_files` deletes the temporaries of (``.best.pt.sha256.x9y8z7w6.tmp``).
CHECKPOINT_FILES = r"(?:step-\d+|best)\.pt(?:\.sha256)?"
#: The first byte of torch's legacy (pre-1.6, non-zip) format: a pickle's PROTO opcode. Any other file must be
#: a zip archive (torch.save's format since torch 1.6) and is verified as one.
_LEGACY_FORMAT_FIRST_BYTE = b"\x80"
_ANSI_ESCAPE = re.compile(r"\x1b\[[0-9;]*m")


# ------------------------------------------------------------------- Atomic file I/O with a SHA-256 sidecar
def sidecar_path(path: str | os.PathLike[str]) -> Path:
    """The ``.sha256`` file that belongs to checkpoint ``path``."""
    return Path(f"{os.fspath(path)}{SIDECAR_SUFFIX}")


def save_checkpoint(path: str | os.PathLike[str], payload: Mapping[str, Any]) -> Path:
    """``torch.save`` ``payload`` to ``path`` atomically with its SHA-256 sidecar; returns ``path``.

    Order: old sidecar deleted, new file renamed in, new sidecar written. A crash at any point leaves a file with
    its own digest or one without a sidecar (verified by its zip CRCs), never a file beside another's digest.
    """
    buffer = io.BytesIO()
    torch.save(dict(payload), buffer)
    data = buffer.getvalue()
    target = Path(path)
    side = sidecar_path(target)
    remove_durably(side)
    atomic_write_bytes(target, data)
    atomic_write_bytes(side, f"{hashlib.sha256(data).hexdigest()}  {target.name}\n".encode())
    return target


def _file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


#: What reading a damaged zip archive raises (bad headers, sizes, flags, compression or CRC; 30,000 randomly damaged
#: checkpoint files raised nothing else). Anything else (MemoryError, a bug) propagates: taken for damage, it would
#: make a resume skip the newest good checkpoint, which the resumed training then overwrites.
_ZIP_ERRORS = (zipfile.BadZipFile, zipfile.LargeZipFile, NotImplementedError, RuntimeError, ValueError,
               OSError, EOFError, struct.error, zlib.error, UnicodeDecodeError)


def _verify_zip_records(target: Path) -> bool:
    """Check the CRC-32 of every member of ``target``'s zip archive. False if ``target`` is in torch's legacy
    pickle format (nothing to check); raises CheckpointError if the archive is unreadable or a CRC fails."""
    with target.open("rb") as handle:
        if handle.read(1) == _LEGACY_FORMAT_FIRST_BYTE:
            return False
    try:
        with zipfile.ZipFile(target) as archive:
            bad_member = archive.testzip()
    except _ZIP_ERRORS as exc:
        raise CheckpointError(
            f"{target}: checkpoint is corrupt or truncated ({target.stat().st_size} bytes; its zip archive cannot "
            f"be read: {exc}); it was not loaded. Use an earlier checkpoint."
        ) from None
    if bad_member is not None:
        raise CheckpointError(
            f"{target}: checkpoint is corrupt (its record {bad_member} fails the CRC-32 check); it was not loaded. "
            "Use an earlier checkpoint."
        )
    return True


def verify_checkpoint(path: str | os.PathLike[str]) -> bool:
    """Check ``path``'s integrity: against its ``.sha256`` sidecar if there is one, else by the CRC-32 of every
    record of its zip archive. True if verified; False if it cannot be verified (no sidecar and torch's legacy
    non-zip format); raises CheckpointError if the file is missing or fails the check."""
    target = Path(path)
    if not target.is_file():
        raise CheckpointError(f"{target}: checkpoint not found")
    side = sidecar_path(target)
    if not side.is_file():
        return _verify_zip_records(target)
    text = side.read_text(encoding="utf-8", errors="replace").split()
    if not text or not re.fullmatch(r"[0-9a-f]{64}", text[0]):
        raise CheckpointError(
            f"{side}: malformed SHA-256 sidecar; delete it to load {target.name} verified by its zip CRCs only"
        )
    actual = _file_sha256(target)
    if actual != text[0]:
        raise CheckpointError(
            f"{target}: checkpoint is corrupt or truncated ({target.stat().st_size} bytes, SHA-256 {actual[:12]}… "
            f"but {side.name} records {text[0][:12]}…); it was not loaded. Use an earlier checkpoint."
        )
    return True


_ACFNET_FILES = ("Use a checkpoint written by acfnet (a training run, or `python -m acfnet convert-psmnet` for PSMNet "
                 "weights).")


def _load_failure(target: Path, exc: BaseException, fix: str) -> str:
    """The message for a checkpoint ``torch.load(weights_only=True)`` could not read, ending a refusal with
    ``fix``. torch's own text for a weights-only refusal explains how to load the file anyway; only its reason
    (the offending global) is kept."""
    text = _ANSI_ESCAPE.sub("", str(exc)).strip()
    if isinstance(exc, pickle.UnpicklingError) and "weights only" in text.lower():
        match = re.search(r"WeightsUnpickler error:\s*(.+?)(?:\.\s|\.?$)", text, flags=re.MULTILINE)
        reason = match.group(1).strip() if match else "an object that is not a tensor or plain data"
        reason = re.sub(r"\s*was not an allowed global by default", "", reason)
        return (
            f"{target}: refused: the file holds Python objects other than tensors and plain data ({reason}). "
            f"acfnet reads checkpoints as tensors and plain data only and never runs code from a file, so it was "
            f"not loaded. {fix}"
        )
    first = text.splitlines()[0] if text else type(exc).__name__
    if re.search(r"weights_only|safe_globals|trust", first):
        first = type(exc).__name__  # never repeat advice to load unsafely
    return f"{target}: cannot read the checkpoint (corrupt, truncated or not a torch file): {first}"


def load_plain_data(target: Path, map_location: str | torch.device = "cpu", fix: str = _ACFNET_FILES) -> Any:
    """``torch.load(target, weights_only=True)``, unverified; CheckpointError naming the file (never torch's
    advice on loading it unsafely, a refusal ending with ``fix``) for whatever a damaged or foreign file raises
    (MemoryError propagates)."""
    try:
        return torch.load(target, map_location=map_location, weights_only=True)
    except MemoryError:  # not damage: taken for it, a resume would skip the newest good checkpoint
        raise
    except Exception as exc:  # a damaged pickle can raise nearly anything (IndexError, KeyError, struct.error…)
        raise CheckpointError(_load_failure(target, exc, fix)) from None


def load_checkpoint(path: str | os.PathLike[str], map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Verify (:func:`verify_checkpoint`) and load a checkpoint with ``torch.load(weights_only=True)``.

    Raises CheckpointError (naming the file and what to do) if it is missing, fails its integrity check, cannot
    be unpickled (truncated, not a torch file), holds objects other than plain data and tensors (refused), or
    is not a dict. Warns (RuntimeWarning) when the file could not be verified.
    """
    target = Path(path)
    if not verify_checkpoint(target):
        warnings.warn(
            f"{target}: integrity unverified (no {SIDECAR_SUFFIX} sidecar, and torch's legacy non-zip format has "
            "no checksums); loading it as tensors and plain data",
            RuntimeWarning,
            stacklevel=2,
        )
    payload = load_plain_data(target, map_location)
    if not isinstance(payload, dict):
        raise CheckpointError(f"{target}: expected a dict checkpoint, found {type(payload).__name__}")
    return payload


# ------------------------------------------------------- Run folders: step files, keep-last-K, latest valid
def step_checkpoint_name(step: int) -> str:
    """File name of the checkpoint after ``step`` optimizer steps."""
    return f"step-{step:08d}.pt"


def list_step_checkpoints(folder: str | os.PathLike[str]) -> list[tuple[int, Path]]:
    """``(step, path)`` of the step checkpoints in ``folder``, oldest first."""
    root = Path(folder)
    if not root.is_dir():
        return []
    matches = ((_STEP_FILE.match(child.name), child) for child in root.iterdir())
    return sorted((int(match.group(1)), child) for match, child in matches if match and child.is_file())


def scan_step_checkpoints(
    folder: str | os.PathLike[str],
) -> tuple[tuple[Path, dict[str, Any]] | None, list[tuple[Path, str]]]:
    """Try the step checkpoints of ``folder`` newest first until one verifies and loads (none is loaded
    unverified: a file failing its check is rejected with the reason, and skipped with a RuntimeWarning).

    Returns ``(found, rejected)``: the first that loads as ``(path, payload)`` (None if none does) and every
    newer one that did not as ``(path, reason)``, newest first."""
    rejected: list[tuple[Path, str]] = []
    for _, path in reversed(list_step_checkpoints(folder)):
        try:
            return (path, load_checkpoint(path)), rejected
        except CheckpointError as exc:
            rejected.append((path, str(exc)))
            warnings.warn(f"skipping unusable checkpoint: {exc}", RuntimeWarning, stacklevel=2)
    return None, rejected


def prune_step_checkpoints(folder: str | os.PathLike[str], keep_last: int) -> list[Path]:
    """Delete all but the newest ``keep_last`` step checkpoints (and their sidecars); returns the deleted."""
    checkpoints = [path for _, path in list_step_checkpoints(folder)]
    stale = checkpoints[: max(0, len(checkpoints) - keep_last)]
    for path in stale:
        path.unlink(missing_ok=True)
        sidecar_path(path).unlink(missing_ok=True)
    return stale


# --------------------------------- RNG state (python, numpy, torch CPU, CUDA) as weights_only-loadable data
def capture_rng_state() -> dict[str, Any]:
    """The state of every global RNG, as lists / ints / tensors (loadable with ``weights_only=True``)."""
    version, internal, gauss = random.getstate()
    key, pos_array, pos, has_gauss, cached = np.random.get_state(legacy=True)  # noqa: NPY002 (the global RNG)
    return {
        "python": {"version": version, "state": list(internal), "gauss": gauss},
        "numpy": {
            "key": key,
            "state": torch.from_numpy(np.asarray(pos_array, dtype=np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached),
        },
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() and torch.cuda.is_initialized() else [],
    }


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


# ----------------------------------------- Model state: extraction, matching, loading with named mismatches
def extract_model_state(payload: Mapping[str, Any], source: str = "checkpoint") -> dict[str, torch.Tensor]:
    """The model state dict of a checkpoint: ``payload["model"]`` (ours), ``payload["state_dict"]`` (PSMNet
    style) or the payload itself; wrapper prefixes (``module.``, ``_orig_mod.``) are stripped."""
    state = payload.get("model", payload.get("state_dict", payload))
    if not isinstance(state, Mapping) or \
            not all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()):
        raise CheckpointError(f"{source}: no model state dict found (expected a 'model' or 'state_dict' entry)")
    from acfnet.models.psmnet_import import strip_wrapper_prefixes

    return strip_wrapper_prefixes(state)


def describe_state_mismatch(
    expected: Mapping[str, torch.Tensor], found: Mapping[str, torch.Tensor], limit: int = 8, *,
    counters_optional: bool = False,
) -> str | None:
    """A one-paragraph description of how state dict ``found`` differs from ``expected``, or None if it fits.

    Names missing keys, unexpected keys and shape-mismatched tensors (``name: checkpoint [..] vs model [..]``),
    at most ``limit`` of each. ``counters_optional``: BatchNorm's ``num_batches_tracked`` counters may be
    missing (torch < 0.4.1 wrote none).
    """
    missing = [k for k in expected
               if k not in found and not (counters_optional and k.endswith("num_batches_tracked"))]
    unexpected = [k for k in found if k not in expected]
    shapes = [
        f"{k}: checkpoint {list(found[k].shape)} vs model {list(expected[k].shape)}"
        for k in expected
        if k in found and tuple(found[k].shape) != tuple(expected[k].shape)
    ]
    from acfnet.models.psmnet_import import named_counts

    groups = (("missing in the checkpoint", missing), ("unexpected in the checkpoint", unexpected),
              ("with a different shape", shapes))
    return named_counts(groups, limit) or None


def load_model_state(model: torch.nn.Module, state: Mapping[str, torch.Tensor], source: str) -> None:
    """``model.load_state_dict(state, strict=True)`` raising CheckpointError that names mismatching tensors."""
    expected = model.state_dict()
    problem = describe_state_mismatch(expected, state)
    if problem is not None:
        from acfnet.models.dmb_import import dmb_hint

        raise CheckpointError(
            f"{source}: the checkpoint does not match the model architecture ({problem}). Is it from another "
            f"model / variant / max_disp? Use the config it was trained with.{dmb_hint(state)}"
        )
    model.load_state_dict(dict(state), strict=True)
