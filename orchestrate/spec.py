"""Sweep files: schema, validation and expansion into trials. Never imports Ray (``--dry-run`` is instant).

The file format (:class:`SweepFile`) is documented with an example in docs/sweeps.md, "The sweep file". Every
relative path (``base``, ``storage`` unless a URI, ``workdir``, a relative ``sqlite:///`` URI, override values of
path-like keys such as ``data.root``) is made absolute against the sweep file's folder here, before any trial
starts (Ray trials run in another working directory). Errors are :class:`SweepError` (a
:class:`acfnet.errors.ConfigError`) naming the key path, the file and the fix.
"""

from __future__ import annotations

import contextlib
import hashlib
import itertools
import json
import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from annotated_types import Ge, Gt, MinLen
from pydantic import AfterValidator

from acfnet.config import SHIPPED_CONFIG_DIR as SHIPPED_CONFIGS
from acfnet.config import is_existing_file, tracking_uri_problem
from acfnet.data.paths import NO_HOME
from acfnet.errors import ConfigError
from acfnet.schema import Sources, convert, error_message, suggest
from acfnet.yaml_io import load_yaml
from orchestrate.storage import Storage, is_uri, suffixed, uri_problem

#: Most trials (grid points × seeds) a sweep may have unless its file (``max_trials``) or the command line
#: (``--max-trials``) says more: the count is checked arithmetically before a single trial is built.
DEFAULT_MAX_TRIALS = 1000
_NAME_RE = re.compile(r"^[A-Za-z0-9_.-]+$")
_DOTTED_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*$")
# Override keys whose (string) values are file-system paths: resolved against the sweep file's folder.
_PATH_KEY_RE = re.compile(r"(^|\.)(root|.*_root|.*_dir|.*_path|path|checkpoint|pretrained|init_from|out_dir)$")
# Keys the orchestrator sets itself for every trial; a sweep file must not set them.
RESERVED_KEYS = ("out_dir", "tracking.run_id", "tracking.parent_run_id", "tracking.tracking_uri",
                 "tracking.experiment", "tracking.enabled", "train.seed")


class SweepError(ConfigError):
    """A sweep file (or one of its trials' configs) is invalid. ``key`` is the dotted key path in the file."""


@dataclass(frozen=True)
class MetricSpec:
    """The metric the sweep is judged by (as reported by the trainer's ``on_eval``), and its direction."""

    name: str
    mode: Literal["min", "max"] = "min"

    def validate(self, prefix: str = "metric") -> None:
        if not self.name:
            raise SweepError(f"{prefix}.name", f"expected the metric's name (e.g. val/epe), got {self.name!r}")


_CUSTOM_RESOURCE_RE = re.compile(r"[A-Za-z][A-Za-z0-9_.\-]*")
_RAY_OWN_RESOURCES = ("cpu", "gpu", "memory", "object_store_memory")


@dataclass(frozen=True)
class Resources:
    """Resources of one trial. With ``workers > 1`` the cpu/gpu amounts are per worker (Ray Train DDP).
    ``custom``: Ray custom resources (``ray start --resources='{"NAME": N}'``) each trial (each worker) needs."""

    cpu: Annotated[float, Gt(0)] = 1.0
    gpu: Annotated[float, Ge(0)] = 0.0
    workers: Annotated[int, Ge(1)] = 1
    custom: dict[str, Annotated[float, Gt(0)]] = field(default_factory=dict)

    def validate(self, prefix: str = "resources") -> None:
        for name in self.custom:
            if not _CUSTOM_RESOURCE_RE.fullmatch(name) or name.lower() in _RAY_OWN_RESOURCES:
                raise SweepError(f"{prefix}.custom.{name}", "expected the name of a Ray custom resource (letters, "
                                 "digits, '_', '-', '.', starting with a letter; not CPU, GPU, memory, "
                                 f"object_store_memory: use cpu / gpu for those), got {name!r}")
        if self.gpu > 1 and not float(self.gpu).is_integer():
            raise SweepError(f"{prefix}.gpu", f"fractional GPUs must be <= 1 (packing trials on one GPU), got "
                             f"{self.gpu:g}; for several GPUs use an integer or 'workers'")
        if self.workers > 1 and self.gpu and not float(self.gpu).is_integer():
            raise SweepError(f"{prefix}.gpu", f"with workers > 1 each worker needs whole GPUs (DDP/NCCL), got "
                             f"{self.gpu:g}")

    def describe(self) -> str:
        text = f"cpu={self.cpu:g}"
        if self.gpu:
            text += f" gpu={self.gpu:g}"
        text += "".join(f" {name}={amount:g}" for name, amount in sorted(self.custom.items()))
        if self.workers > 1:
            text += f" x{self.workers} workers"
        return text


@dataclass(frozen=True)
class CheckpointPolicy:
    """``keep``: checkpoints Ray Tune keeps per trial; ``every``: ``train.checkpoint_every`` (None = base's)."""

    keep: Annotated[int, Ge(1)] = 2
    every: Annotated[int, Ge(1)] | None = None


@dataclass(frozen=True)
class MlflowSpec:
    """MLflow store of the sweep: a tracking URI, an experiment name and (for local stores) artifacts."""

    tracking_uri: str
    experiment: str
    artifact_location: str | None = None


@dataclass(frozen=True)
class Axis:
    """One axis of the grid: a single key (``grid``) or several keys varied together (``zip``)."""

    keys: tuple[str, ...]
    values: tuple[tuple[Any, ...], ...]  # one tuple per position, aligned with ``keys``
    source_key: str  # where it was declared, e.g. "grid.loss.sigma" or "zip[0]"

    @property
    def label(self) -> str:
        return "+".join(self.keys)


@dataclass(frozen=True)
class TrialPlan:
    """One trial: a grid point and a seed, with its stable id and every override that makes its config."""

    trial_id: str
    index: int
    point: dict[str, Any]  # dotted key -> grid value (all axes)
    seed: int
    overrides: dict[str, Any]  # sweep overrides + smoke overrides + grid point + seed (not the run wiring)
    out_dir: Path

    @property
    def group_id(self) -> str:
        """The grid point without the seed: trials sharing it are averaged in the summary."""
        return point_slug(self.point) or "base"


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep file, with every path absolute and the smoke section applied when ``smoke``."""

    name: str
    source: Path
    base: Path
    overrides: dict[str, Any]
    axes: tuple[Axis, ...]
    seeds: tuple[int, ...]
    metric: MetricSpec
    resources: Resources
    retries: int
    checkpoint: CheckpointPolicy
    storage: Storage  # a folder (Path) or a URI (str): Tune's experiment, <storage>/tune
    #: The node-local folder: trials' out_dirs (a cache of Tune's checkpoints), report/, the default MLflow store
    #: (a folder storage itself unless the file's ``workdir`` says otherwise).
    workdir: Path
    mlflow: MlflowSpec
    smoke: bool = False
    description: str = ""
    raw: dict[str, Any] = field(default_factory=dict, repr=False)

    @property
    def storage_is_uri(self) -> bool:
        return not isinstance(self.storage, Path)

    @property
    def grid_keys(self) -> list[str]:
        return [k for axis in self.axes for k in axis.keys]

    @property
    def trials_dir(self) -> Path:
        return self.workdir / "trials"

    @property
    def report_dir(self) -> Path:
        return self.workdir / "report"

    def command(self, module: str = "sweep") -> str:
        """``python -m orchestrate.<module> <sweep file> [--smoke]``: the command of that module for this sweep."""
        return f"python -m orchestrate.{module} {self.source}{' --smoke' if self.smoke else ''}"


# ---------------------------------------------------------------------------------------------- the file's schema
# What a sweep file may say, as typed sections converted by acfnet.schema (pydantic), like the experiment
# configs: unknown keys, wrong types and out-of-range numbers are refused there, naming the key and the fix.
# The rules of overridden and varied keys and values run there too (AfterValidator: a ConfigError raised in a
# rule gets the dotted key of the value, e.g. grid.loss.sigma[1]); repeats and zip lengths are checked below.


def _dotted_key(key: str) -> str:
    """An overridden or varied key: dotted (``loss.sigma``) and not one the orchestrator sets."""
    if not _DOTTED_RE.match(key):
        raise ConfigError("", f"{key!r} is not a dotted config key such as 'loss.sigma'")
    if key in RESERVED_KEYS:
        raise ConfigError("", f"{key!r} is set by the orchestrator for every trial; remove it (seeds go in "
                          "'seeds', storage in 'storage', tracking in 'mlflow')")
    return key


def _scalar(value: Any) -> Any:
    """Override / grid values are YAML scalars or (flat) lists of scalars, e.g. level_weights."""
    scalar = (str, int, float, bool, type(None))
    if isinstance(value, scalar):
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError("", f"value {value!r} is not finite")
        return value
    if isinstance(value, list) and all(isinstance(v, scalar) for v in value):
        return list(value)
    raise ConfigError("", f"value {value!r} must be a number, string, bool, null or a flat list of those")


_BASE_FIX = ("name a training config (e.g. 'sceneflow_acfnet_uniform.yaml', shipped under acfnet/configs, or a path "
             "relative to the sweep file)")
_MAPPING = dict[str, Any] | None
_KEY = Annotated[str, AfterValidator(_dotted_key)]
_VALUE = Annotated[Any, AfterValidator(_scalar)]
_OVERRIDES = dict[_KEY, _VALUE] | None
_AXES = dict[_KEY, Annotated[list[_VALUE], MinLen(1)]]  # grid, or one zip group: key -> its values
_SEEDS = Annotated[list[Annotated[int, Ge(0)]], MinLen(1)]


@dataclass(frozen=True)
class MlflowSection:
    """``mlflow:``: where the sweep is tracked (defaults: a SQLite store in the sweep's workdir)."""

    tracking_uri: str | None = None
    experiment: str | None = None
    artifact_location: str | None = None


@dataclass(frozen=True, kw_only=True)
class SmokeSection:
    """``smoke:``: what ``--smoke`` changes (a smaller budget on the same code path). The top level of a sweep
    file has these keys too (:class:`SweepFile`)."""

    base: str | None = None
    overrides: _OVERRIDES = None
    grid: _AXES | None = None
    zip: Any = None
    seeds: Any = None
    resources: _MAPPING = None
    retries: Annotated[int, Ge(0)] | None = None
    storage: str | None = None
    workdir: str | None = None
    checkpoint: _MAPPING = None


@dataclass(frozen=True, kw_only=True)
class SweepFile(SmokeSection):
    """The top level of a sweep file (docs/sweeps.md, "The sweep file"): the keys of a smoke section (a required
    ``base``, two retries by default) and its own; sections are checked by :func:`load_sweep`."""

    name: str
    base: str = field(metadata={"doc": _BASE_FIX})
    metric: Any = field(metadata={"doc": "e.g. 'metric: {name: val/epe, mode: min}'"})
    description: str | None = None
    retries: Annotated[int, Ge(0)] = 2
    mlflow: MlflowSection | None = None
    smoke: SmokeSection | None = None
    max_trials: Annotated[int, Ge(1)] | None = None

    def validate(self, prefix: str = "") -> None:
        if not _NAME_RE.match(self.name):
            raise SweepError("name", f"expected a name of letters, digits, '_', '.', '-', got {self.name!r}")


# ---------------------------------------------------------------------------------------------- parsing


def _err(key: str, message: str, source: Path) -> SweepError:
    return SweepError(key, message, str(source))


def resolve_base(base: Any, source: Path, key: str = "base") -> Path:
    """``base`` relative to the sweep file, else a shipped config name under acfnet/configs."""
    if not isinstance(base, str) or not base or "\x00" in base:
        raise _err(key, f"missing: {_BASE_FIX}", source)
    candidates = [(source.parent / base).resolve(), (SHIPPED_CONFIGS / base).resolve()]
    if not base.endswith((".yaml", ".yml")):
        candidates.append((SHIPPED_CONFIGS / f"{base}.yaml").resolve())
    for candidate in candidates:
        if is_existing_file(candidate):
            return candidate
    names = sorted(p.name for p in SHIPPED_CONFIGS.glob("[!_]*.yaml"))
    shipped = ", ".join(names) or "none found"
    raise _err(key, f"config {base!r} not found{suggest(Path(base).name, names)}; looked at "
               f"{', '.join(map(str, candidates))}. Shipped configs: {shipped}", source)


def _beside(path: str | Path, source: Path, key: str) -> Path:
    """``path`` (``~`` expanded) made absolute against the sweep file's folder when relative."""
    try:
        path = Path(path).expanduser()
    except RuntimeError:  # '~user' with no home directory
        raise _err(key, f"{str(path)!r}: {NO_HOME}", source) from None
    return path if path.is_absolute() else (source.parent / path).resolve()


def _resolve_path_value(key: str, value: Any, source: Path, where: str) -> Any:
    if isinstance(value, str) and value and _PATH_KEY_RE.search(key) and "://" not in value and "\x00" not in value:
        return str(_beside(value, source, where))
    return value


def _parse_overrides(raw: Mapping[str, Any] | None, source: Path, where: str) -> dict[str, Any]:
    """``overrides`` (keys and values checked by the schema), path values made absolute."""
    return {key: _resolve_path_value(key, value, source, f"{where}.{key}") for key, value in (raw or {}).items()}


def _axis(columns: Mapping[str, list[Any]], where: str, source: Path, zipped: bool) -> Axis:
    """An axis of ``columns`` (key -> its values, of equal lengths), path values made absolute, each value (a zip
    group's: each row) once."""
    resolved = {key: [_resolve_path_value(key, v, source, f"{where}.{key}" if zipped else where) for v in values]
                for key, values in columns.items()}
    rows = tuple(zip(*resolved.values()))
    seen: dict[str, int] = {}
    for i, value in enumerate(list(row) if zipped else row[0] for row in rows):
        token = json.dumps(value, sort_keys=True)
        if token in seen:
            raise _err(f"{where}[{i}]", f"value {value!r} repeats {where}[{seen[token]}]; each grid value once "
                       "(use 'seeds' for repetitions)", source)
        seen[token] = i
    return Axis(keys=tuple(resolved), values=rows, source_key=where)


def _parse_grid(raw: Mapping[str, list[Any]] | None, where: str, source: Path) -> list[Axis]:
    return [_axis({key: values}, f"{where}.{key}", source, zipped=False) for key, values in (raw or {}).items()]


def _parse_zip(raw: Any, where: str, source: Path) -> list[Axis]:
    if raw is None:
        return []
    groups = raw if isinstance(raw, list) else [raw]
    axes = []
    for gi, group in enumerate(groups):
        gwhere = f"{where}[{gi}]" if isinstance(raw, list) else where
        checked = _section(_AXES, group, gwhere, source)
        if not checked:
            raise _err(gwhere, "a zip group needs at least one key -> list of values", source)
        if len({len(column) for column in checked.values()}) != 1:
            desc = ", ".join(f"{k}: {len(column)}" for k, column in checked.items())
            raise _err(gwhere, f"zipped lists must have equal lengths, got {desc}", source)
        axes.append(_axis(checked, gwhere, source, zipped=True))
    return axes


def _parse_seeds(raw: Any, where: str, source: Path) -> tuple[int, ...]:
    """``seeds``: one non-negative integer or a non-empty list of distinct ones; none given: seed 0."""
    if raw is None:
        return (0,)
    seeds = _section(_SEEDS if isinstance(raw, list) else Annotated[int, Ge(0)], raw, where, source)
    seeds = seeds if isinstance(seeds, list) else [seeds]
    if len(set(seeds)) != len(seeds):
        raise _err(where, f"seeds repeat: {seeds!r}", source)
    return tuple(seeds)


def _section(tp: type, data: Any, where: str, source: Path) -> Any:
    """A typed part of the sweep file, converted and checked by the shared schema layer (acfnet.schema)."""
    return convert(tp, data, prefix=where, sources=Sources(str(source)), error_class=SweepError)


def _merged_section(tp: type, raw: Mapping[str, Any] | None, where: str, source: Path, default: Any = None) -> Any:
    """``resources`` / ``checkpoint``: a smoke section's keys replace those of ``default`` (the sweep's)."""
    return _section(tp, {**(asdict(default) if default else {}), **(raw or {})}, where, source)


def _resolve_folder(raw: str, where: str, source: Path,
                    expected: str = "a local folder path (relative to the sweep file, or absolute)") -> Path:
    if not raw or "\x00" in raw or is_uri(raw):
        raise _err(where, f"expected {expected}, got {raw!r}", source)
    return _beside(raw, source, where)


def _resolve_storage(raw: str | None, where: str, source: Path, default: Storage) -> Storage:
    """A folder (made absolute against the sweep file's folder) or a URI that pyarrow opens (kept as given)."""
    if raw is None:
        return default
    if is_uri(raw) and "\x00" not in raw:
        if (problem := uri_problem(raw)) is not None:
            raise _err(where, problem, source)
        return raw
    return _resolve_folder(raw, where, source, "a folder path or a URI such as s3://bucket/prefix")


def _resolve_workdir(raw: str | None, where: str, source: Path, storage: Storage, default: Path) -> Path:
    """``workdir`` as given, else a folder storage itself (nothing moves), else ``default``."""
    if raw is not None:
        return _resolve_folder(raw, where, source)
    return storage if isinstance(storage, Path) else default


def _parse_mlflow(section: MlflowSection, source: Path, workdir: Path, name: str) -> MlflowSpec:
    """The MLflow store (default: ``sqlite:///<workdir>/mlflow.db``, artifacts in ``<workdir>/mlartifacts``)."""
    uri, artifacts = section.tracking_uri, section.artifact_location
    if uri is None:
        uri = f"sqlite:///{workdir / 'mlflow.db'}"
        artifacts = artifacts or (workdir / "mlartifacts").as_uri()
    elif "://" not in uri:
        raise _err("mlflow.tracking_uri", f"{uri!r} is not a URI; use sqlite:///path/to/mlflow.db or an "
                   "MLflow server's http(s)://host:port", source)
    elif (problem := tracking_uri_problem(uri)) is not None:
        raise _err("mlflow.tracking_uri", problem, source)
    elif uri.startswith("sqlite:///"):
        db = _beside(uri[len("sqlite:///"):], source, "mlflow.tracking_uri")
        uri = f"sqlite:///{db}"
        artifacts = artifacts or (db.parent / "mlartifacts").as_uri()
    if artifacts is not None:
        if not artifacts or "\x00" in artifacts:
            raise _err("mlflow.artifact_location", f"expected a URI or folder, got {artifacts!r}", source)
        if "://" not in artifacts:
            artifacts = _beside(artifacts, source, "mlflow.artifact_location").as_uri()
    experiment = f"acfnet-{name}" if section.experiment is None else section.experiment
    if not experiment:
        raise _err("mlflow.experiment", f"expected a name, got {experiment!r}", source)
    return MlflowSpec(tracking_uri=uri, experiment=experiment, artifact_location=artifacts)


def count_trials(axes: Sequence[Axis], seeds: Sequence[int]) -> int:
    """Trials of a sweep without building them: the product of the axis lengths times the seeds."""
    return math.prod(len(axis.values) for axis in axes) * len(seeds)


def _check_trial_count(axes: Sequence[Axis], seeds: Sequence[int], limit: int, limit_from: str,
                       source: Path) -> None:
    count = count_trials(axes, seeds)
    if count <= limit:
        return
    shape = " × ".join(f"{a.label}: {len(a.values):,}" for a in axes) or "no axes"
    raise _err("grid", f"{count:,} trials ({count // len(seeds):,} grid points [{shape}] × {len(seeds):,} seed(s)) "
               f"exceed the limit of {limit:,} ({limit_from}); narrow the grid, or raise the limit with "
               "'max_trials: N' in the sweep file or --max-trials N", source)


def load_sweep(path: str | Path, *, smoke: bool = False, max_trials: int | None = None) -> SweepSpec:
    """Read and validate a sweep file; with ``smoke`` apply its ``smoke`` section. Raises SweepError.

    A sweep of more than ``max_trials`` trials (default: the file's ``max_trials``, else
    :data:`DEFAULT_MAX_TRIALS`) is refused with its count, computed before any trial is built."""
    try:
        source = Path(path).expanduser().resolve()
    except RuntimeError:  # '~user' with no home directory
        raise SweepError("<file>", f"sweep file {str(path)!r}: {NO_HOME}", str(path)) from None
    if not is_existing_file(source):
        folder = source.parent if any(source.parent.glob("*.yaml")) else SHIPPED_CONFIGS.parents[1] / "sweeps"
        names = sorted(p.name for p in folder.glob("*.yaml"))
        raise SweepError("<file>", f"sweep file not found: {source}{suggest(source.name, names)}; the sweep files "
                         f"in {folder}: {', '.join(names)}", str(source))
    try:
        text = source.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise _err("<file>", f"cannot read the sweep file: {exc}", source) from None
    try:
        raw = load_yaml(text, str(source), key="<file>", error_class=SweepError)
    except SweepError as exc:
        if exc.key != "<file>":  # a duplicate key or an alias bomb: already names its key and line
            raise
        raise _err("<file>", f"not valid YAML: {error_message(exc)}", source) from None
    if not isinstance(raw, Mapping):
        raise _err("<file>", f"expected a mapping at the top level, got {type(raw).__name__}", source)
    top: SweepFile = _section(SweepFile, raw, "", source)

    name = top.name
    base = resolve_base(top.base, source)
    overrides = _parse_overrides(top.overrides, source, "overrides")
    grid_axes, zip_axes = _parse_grid(top.grid, "grid", source), _parse_zip(top.zip, "zip", source)
    seeds = _parse_seeds(top.seeds, "seeds", source)
    metric = _section(MetricSpec, {"name": top.metric} if isinstance(top.metric, str) else top.metric, "metric", source)
    resources = _merged_section(Resources, top.resources, "resources", source)
    retries = top.retries
    checkpoint = _merged_section(CheckpointPolicy, top.checkpoint, "checkpoint", source)
    storage = _resolve_storage(top.storage, "storage", source, source.parent / "runs" / name)
    workdir = _resolve_workdir(top.workdir, "workdir", source, storage, source.parent / "runs" / name)
    limits = ((max_trials, "--max-trials"), (top.max_trials, "max_trials in the sweep file"),
              (DEFAULT_MAX_TRIALS, "the default"))
    limit, limit_from = next((n, origin) for n, origin in limits if n is not None)

    smoke_section = top.smoke or SmokeSection()
    smoke_set = set(raw.get("smoke") or {})  # the keys the smoke section gives (None = not given)
    smoke_overrides = _parse_overrides(smoke_section.overrides, source, "smoke.overrides")
    smoke_axes = _parse_grid(smoke_section.grid, "smoke.grid", source)
    smoke_zip = _parse_zip(smoke_section.zip, "smoke.zip", source)
    grid_keys = {a.keys[0] for a in grid_axes}
    for axis in smoke_axes:
        if axis.keys[0] not in grid_keys:
            raise _err(axis.source_key, f"smoke.grid may only narrow existing grid axes "
                       f"({', '.join(sorted(grid_keys)) or 'none'}); put fixed values in smoke.overrides",
                       source)
    smoke_seeds = _parse_seeds(smoke_section.seeds, "smoke.seeds", source) if "seeds" in smoke_set else None
    smoke_resources = _merged_section(Resources, smoke_section.resources, "smoke.resources", source, resources)
    smoke_checkpoint = _merged_section(CheckpointPolicy, smoke_section.checkpoint, "smoke.checkpoint", source,
                                       checkpoint)
    smoke_storage = _resolve_storage(smoke_section.storage, "smoke.storage", source, suffixed(storage, "-smoke"))
    # smoke.workdir, else <workdir>-smoke when the file names a workdir, else as for the sweep (a folder storage).
    smoke_workdir = (suffixed(workdir, "-smoke") if top.workdir is not None and smoke_section.workdir is None
                     else _resolve_workdir(smoke_section.workdir, "smoke.workdir", source, smoke_storage,
                                           source.parent / "runs" / f"{name}-smoke"))

    mlflow_section = top.mlflow or MlflowSection()
    if smoke:
        if "base" in smoke_set:
            base = resolve_base(smoke_section.base, source, "smoke.base")
        overrides = {**overrides, **smoke_overrides}
        replaced = {a.keys[0]: a for a in smoke_axes}
        grid_axes = [replaced.get(a.keys[0], a) for a in grid_axes]
        zip_axes = smoke_zip if "zip" in smoke_set else zip_axes
        seeds = smoke_seeds or seeds
        resources, checkpoint = smoke_resources, smoke_checkpoint
        retries = retries if smoke_section.retries is None else smoke_section.retries
        if "base" in smoke_set and "checkpoint" not in smoke_set:
            # checkpoint.every is in steps of the real budget: a smoke base brings its own budget and its own
            # train.checkpoint_every (e.g. 100 of 400 steps), which 'every: 5000' would silently switch off.
            checkpoint = replace(checkpoint, every=None)
        storage, workdir = smoke_storage, smoke_workdir
        # A smoke run never writes into the real sweep's store: only a server URI is shared (new experiment).
        shared_uri = mlflow_section.tracking_uri
        mlflow_section = MlflowSection(
            experiment=f"{mlflow_section.experiment or f'acfnet-{name}'}-smoke",
            tracking_uri=shared_uri if shared_uri and shared_uri.startswith("http") else None)
    mlflow_spec = _parse_mlflow(mlflow_section, source, workdir, name)

    axes = grid_axes + zip_axes
    _check_trial_count(axes, seeds, limit, limit_from, source)
    keys_seen: dict[str, str] = {}
    for axis in axes:
        for key in axis.keys:
            if key in keys_seen:
                raise _err(axis.source_key, f"key {key!r} is varied twice (also in {keys_seen[key]})", source)
            keys_seen[key] = axis.source_key

    return SweepSpec(
        name=name, source=source, base=base, overrides=overrides, axes=tuple(axes), seeds=seeds,
        metric=metric, resources=resources, retries=retries, checkpoint=checkpoint, storage=storage,
        mlflow=mlflow_spec, smoke=smoke, description=top.description or "", raw=raw, workdir=workdir,
    )


# ---------------------------------------------------------------------------------------------- trials


def _slug_value(value: Any) -> str:
    if isinstance(value, list):
        text = ",".join(_slug_value(v) for v in value)
    elif isinstance(value, float):
        text = f"{value:g}"
    else:
        text = str(value)
    return re.sub(r"[^A-Za-z0-9.,+-]", "-", text)


def short_labels(keys: Sequence[str], separator: str) -> dict[str, str]:
    """Each dotted key by its last component (``loss.sigma`` → ``sigma``), or where that is ambiguous among
    ``keys`` in full with ``separator`` for the dots (``loss-sigma``)."""
    last = [k.rsplit(".", 1)[-1] for k in keys]
    return {key: short if last.count(short) == 1 else key.replace(".", separator) for key, short in zip(keys, last)}


def point_slug(point: Mapping[str, Any]) -> str:
    """A readable, file-name-safe text for a grid point: ``sigma=1.2_variant=uniform`` (:func:`short_labels`)."""
    labels = short_labels(list(point), "-")
    return "_".join(f"{labels[key]}={_slug_value(value)}" for key, value in point.items())


def trial_id_for(point: Mapping[str, Any], seed: int) -> str:
    """The stable id of a trial: depends only on its grid point and seed (never on its position)."""
    slug = point_slug(point)
    slug = f"{slug}_seed={seed}" if slug else f"seed={seed}"
    if len(slug) > 80:
        digest = hashlib.sha1(json.dumps([point, seed], sort_keys=True, default=str).encode()).hexdigest()
        slug = f"{slug[:70]}-{digest[:8]}"
    return slug


def expand_trials(spec: SweepSpec) -> list[TrialPlan]:
    """The cartesian product of the axes (zip groups count as one axis) times the seeds, in file order."""
    trials: list[TrialPlan] = []
    seen: dict[str, dict[str, Any]] = {}
    for combo in itertools.product(*(axis.values for axis in spec.axes)):
        point = {key: value for axis, row in zip(spec.axes, combo) for key, value in zip(axis.keys, row)}
        for seed in spec.seeds:
            trial_id = trial_id_for(point, seed)
            if trial_id in seen:
                raise _err("grid", f"grid points {seen[trial_id]} and {point} give the same trial id "
                           f"{trial_id!r}; make the values distinct", spec.source)
            seen[trial_id] = point
            overrides = {**spec.overrides, **point}
            if spec.checkpoint.every is not None:
                overrides.setdefault("train.checkpoint_every", spec.checkpoint.every)
            trials.append(TrialPlan(trial_id=trial_id, index=len(trials), point=dict(point), seed=seed,
                                    overrides=overrides, out_dir=spec.trials_dir / trial_id))
    return trials


def format_override(key: str, value: Any) -> str:
    """``key=value`` with the value in YAML flow style, as ``acfnet.config.load_config`` parses it."""
    # a plain scalar's dump ends with YAML's document end marker ("1.2\n...\n"), which is no part of the value
    text = yaml.safe_dump(value, default_flow_style=True, width=10_000).strip().removesuffix("...").strip()
    return f"{key}={text}"


def override_strings(overrides: Mapping[str, Any]) -> list[str]:
    return [format_override(k, v) for k, v in overrides.items()]


# ---------------------------------------------------------------------------------------------- configs


@dataclass
class ResolvedTrial:
    """A trial whose config ``acfnet.config.load_config`` accepted: the override strings and the flat config."""

    plan: TrialPlan
    overrides: dict[str, Any]  # every override given to load_config (trial + wiring), before the run ids
    flat: dict[str, str]  # acfnet.config.flatten of the resolved config
    missing_data: str | None = None  # "data.root = … does not exist (dataset …)", left by a dry run's check

    def override_strings(self, extra: Mapping[str, Any] | None = None) -> list[str]:
        return override_strings({**self.overrides, **(extra or {})})


def wiring_overrides(spec: SweepSpec, plan: TrialPlan) -> dict[str, Any]:
    """What the orchestrator sets on every trial: absolute out_dir, seed, device, threads, checkpoint keep.

    ``train.device`` / ``train.num_threads`` / ``train.keep_last`` / ``train.progress`` are defaults: a value in
    the sweep's overrides wins. Tracking keys (the MLflow run ids) are added when the runs exist.
    """
    defaults = {
        "train.device": "cuda" if spec.resources.gpu > 0 else "cpu",
        "train.num_threads": max(1, int(spec.resources.cpu)),
        "train.keep_last": spec.checkpoint.keep,
        "train.progress": False,
    }
    return {**{k: v for k, v in defaults.items() if k not in plan.overrides},
            "out_dir": str(plan.out_dir), "train.seed": plan.seed}


def tracking_overrides(spec: SweepSpec, plan: TrialPlan, run_id: str | None, parent_run_id: str | None
                       ) -> dict[str, Any]:
    """The MLflow wiring of a trial: log into the pre-created child run of the sweep's parent run."""
    return {
        "tracking.enabled": True,
        "tracking.tracking_uri": spec.mlflow.tracking_uri,
        "tracking.experiment": spec.mlflow.experiment,
        "tracking.run_name": plan.trial_id,
        "tracking.run_id": run_id,
        "tracking.parent_run_id": parent_run_id,
    }


def _relative_path_fixes(flat: Mapping[str, str]) -> dict[str, str]:
    """Config values that are relative paths (relative to the working directory, as acfnet reads them): made
    absolute against the driver's working directory, since Ray trials run elsewhere."""
    paths = {}
    for key, value in flat.items():
        if (key != "out_dir" and not key.startswith("tracking.") and _PATH_KEY_RE.search(key)
                and value not in ("", "null") and "://" not in value):
            with contextlib.suppress(RuntimeError):  # '~user' with no home: kept as given, reported missing
                paths[key] = Path(value).expanduser()
    return {key: str(path.resolve()) for key, path in paths.items() if not path.is_absolute()}


MISSING_DATA_FIX = ("Download the dataset there, point the sweep's overrides (data.root) at it, or run the pipeline "
                    "on synthetic data with --smoke")


def _dataset_problem(flat: Mapping[str, str]) -> str | None:
    """None if the trial's dataset is synthetic or its root folder exists; else what is missing."""
    dataset = flat.get("data.dataset", flat.get("data.name", ""))
    if dataset in ("synthetic", "motorcycle"):
        return None
    # os.path.exists: False, not an exception, for a name the OS refuses
    missing = [f"{key} = {value}" for key, value in flat.items() if key.startswith("data.")
               and re.search(r"(^|\.|_)root$", key) and value not in ("", "null") and not os.path.exists(value)]
    return f"{missing[0]} does not exist (dataset {dataset or '?'})" if missing else None


def override_origins(spec: SweepSpec, overrides: Mapping[str, Any]) -> dict[str, str]:
    """Where each of a trial's overrides comes from: ``"<sweep file>, grid.loss.sigma"``, ``"<sweep file>,
    overrides.loss.s"`` (``smoke.overrides`` under --smoke), or the orchestrator's own wiring. ``load_config``
    names it in its errors instead of "command-line override"."""
    origins = {key: "the orchestrator's settings of every trial (orchestrate.spec.wiring_overrides)"
               for key in overrides}
    smoke = (spec.raw.get("smoke") or {}) if spec.smoke else {}  # the schema made it a mapping
    for key in spec.overrides:
        section = "smoke.overrides" if key in (smoke.get("overrides") or {}) else "overrides"
        origins[key] = f"{spec.source}, {section}.{key}"
    if spec.checkpoint.every is not None and "train.checkpoint_every" not in spec.overrides:
        section = "smoke.checkpoint" if "checkpoint" in smoke else "checkpoint"
        origins["train.checkpoint_every"] = f"{spec.source}, {section}.every"
    for axis in spec.axes:
        for key in axis.keys:
            origins[key] = f"{spec.source}, {axis.source_key}"
    return {key: origin for key, origin in origins.items() if key in overrides}


def resolve_trial_configs(spec: SweepSpec, trials: Sequence[TrialPlan], *, check_data: bool = True
                          ) -> list[ResolvedTrial]:
    """Validate every trial's config with ``acfnet.config.load_config`` before anything starts.

    Raises SweepError naming the sweep file, the trial and the config key. With ``check_data`` (real runs) the
    dataset folder must exist; without (``--dry-run``), what is missing is in each ``ResolvedTrial.missing_data``.
    """
    from acfnet.config import flatten, load_config

    resolved = []
    for plan in trials:
        overrides = {**plan.overrides, **wiring_overrides(spec, plan)}
        probe = {**overrides, **tracking_overrides(spec, plan, None, None)}
        origins = override_origins(spec, probe)
        for attempt in range(2):
            try:
                cfg = load_config(spec.base, override_strings(probe), override_origins=origins)
            except ConfigError as exc:
                raise SweepError(f"trial {plan.trial_id!r}: {exc.key}", f"{exc}. The trial's grid point is "
                                 f"{plan.point}, its base config {spec.base}", str(spec.source)) from None
            flat = flatten(cfg)
            fixes = _relative_path_fixes(flat)
            if not fixes or attempt == 1:
                break
            overrides.update(fixes)
            probe.update(fixes)
        problem = _dataset_problem(flat)
        if problem and check_data:
            raise SweepError(f"trial {plan.trial_id!r}: data", f"{problem}. {MISSING_DATA_FIX}", str(spec.source))
        resolved.append(ResolvedTrial(plan=plan, overrides=overrides, flat=flat, missing_data=problem))
    return resolved
