"""Experiment configuration: YAML files with ``base:`` inheritance, dotted overrides, typed validation.

An experiment is one :class:`ExperimentConfig`. :func:`load_config` reads, merges, overrides, converts
(:func:`acfnet.schema.convert`) and validates it; every problem is ONE :class:`acfnet.errors.ConfigError`
naming the dotted key, the file or override it came from, and the fix (docs/configs.md, "Loading"). Importing
this module is cheap: the model / loss / data configs are imported only when an ExperimentConfig is built.
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal, get_args

from annotated_types import Ge, Gt, Le, Lt

from acfnet.atomic import atomic_write_text
from acfnet.errors import ConfigError
from acfnet.schema import NonNegativeInt, PositiveInt, Sources, check_fields, convert, error_message, suggest, to_dict

if TYPE_CHECKING:  # pragma: no cover - imported lazily at runtime (see _experiment_namespace)
    from acfnet.data.config import DataConfig
    from acfnet.models.config import ModelConfig
    from acfnet.objective.config import LossConfig

__all__ = [
    "SHIPPED_CONFIG_DIR",
    "EvalConfig",
    "ExperimentConfig",
    "TrackingConfig",
    "TrainConfig",
    "dump_yaml",
    "flatten",
    "from_dict",
    "load_config",
    "load_yaml_tree",
    "parse_override",
    "shipped_configs",
    "to_dict",
    "tracking_uri_problem",
]

#: Folder of the configs shipped with the package (``acfnet/configs/*.yaml``).
SHIPPED_CONFIG_DIR = Path(__file__).resolve().parent / "configs"

Precision = Literal["fp32", "bf16", "fp16"]
PRECISIONS = get_args(Precision)  # acfnet.precision's too
#: Device names a config or the command line may give (``train.device``, ``predict --device``).
DEVICE_RE = re.compile(r"^(auto|cpu|cuda(:\d+)?)$")


def check_device_name(name: str, key: str, source: str | None = None) -> None:
    """Raise ConfigError naming ``key`` (and ``source``) unless ``name`` matches :data:`DEVICE_RE`."""
    if not DEVICE_RE.match(name):
        raise ConfigError(key, f"must be 'auto', 'cpu', 'cuda' or 'cuda:N', got {name!r}", source)


# -------------------------------------------------------------------------------- The engine's own sections
@dataclass
class TrainConfig:
    """How to optimise (paper, "Implementation details": RMSprop, lr 1e-3, batch 3). Units: training stops at
    whichever of ``epochs`` / ``max_steps`` comes first (one is set); a step is one optimizer update of
    ``batch_size`` samples per process; ``lr_milestones`` are epochs, ``checkpoint_every`` / ``eval_every``
    steps (0: only at the end). Every field: docs/configs.md, "train — TrainConfig".
    """

    epochs: PositiveInt | None = None
    max_steps: PositiveInt | None = None
    batch_size: PositiveInt = 3
    optimizer: Literal["rmsprop", "adam"] = "rmsprop"
    lr: Annotated[float, Gt(0), Lt(math.inf)] = 1e-3
    weight_decay: Annotated[float, Ge(0)] = 0.0
    lr_milestones: tuple[PositiveInt, ...] = ()
    lr_gamma: Annotated[float, Gt(0), Le(1)] = 1.0 / 3.0
    warmup_steps: NonNegativeInt = 0
    grad_clip: Annotated[float, Gt(0)] | None = None
    precision: Precision = "fp32"
    seed: NonNegativeInt = 0
    checkpoint_every: NonNegativeInt = 1000
    keep_last: PositiveInt = 3
    eval_every: NonNegativeInt = 0
    log_every: PositiveInt = 10
    best_metric: str = "epe"
    best_mode: Literal["min", "max"] = "min"
    device: str = "auto"
    deterministic: bool = False
    num_threads: PositiveInt | None = None
    init_checkpoint: str | None = None
    init_strict: bool = True
    memory_efficient: bool = True
    progress: bool = True
    freeze_bn: bool = False

    def validate(self, prefix: str = "train") -> None:
        """Raise ConfigError (``prefix.key``) for a value outside its field type or an inconsistent one."""
        check_fields(self, prefix)
        if self.epochs is None and self.max_steps is None:
            raise ConfigError(f"{prefix}.epochs", "set train.epochs or train.max_steps (training needs an end)")
        if list(self.lr_milestones) != sorted(set(self.lr_milestones)):
            raise ConfigError(f"{prefix}.lr_milestones",
                              f"must be strictly increasing epochs, got {list(self.lr_milestones)}")
        if self.lr_milestones and self.epochs is not None and self.lr_milestones[-1] > self.epochs:
            raise ConfigError(
                f"{prefix}.lr_milestones",
                f"milestone {self.lr_milestones[-1]} lies after the last epoch ({self.epochs}); it would "
                "never take effect",
            )
        if self.precision == "fp16" and self.device == "cpu":
            raise ConfigError(f"{prefix}.precision", "fp16 autocast needs CUDA; on CPU use 'bf16' or 'fp32'")
        if not self.best_metric:
            raise ConfigError(f"{prefix}.best_metric", "must name a validation metric, e.g. 'epe'")
        check_device_name(self.device, f"{prefix}.device")


@dataclass
class EvalConfig:
    """Validation / test evaluation (``acfnet.evaluation.run.evaluate_model``); ``benchmark: None`` takes the
    metric protocol from the dataset, ``max_samples: None`` evaluates the whole split."""

    benchmark: str | None = None
    split: Literal["train", "val", "test"] = "val"
    max_samples: PositiveInt | None = None
    batch_size: PositiveInt = 1
    plots: bool = True

    def validate(self, prefix: str = "eval") -> None:
        """Raise ConfigError (``prefix.key``) for a value outside its field type or an unknown benchmark."""
        check_fields(self, prefix)
        if self.benchmark is not None:
            from acfnet.evaluation.benchmarks import BENCHMARKS
            from acfnet.schema import one_of

            if self.benchmark not in BENCHMARKS:
                raise ConfigError(f"{prefix}.benchmark", one_of(self.benchmark, BENCHMARKS))


@dataclass
class TrackingConfig:
    """MLflow tracking of one run; tracking failures never stop training. Where (``tracking_uri: null``: the
    environment's ``MLFLOW_TRACKING_URI``, else ``runs/mlflow.db`` beside the run folder) and which run
    (``run_id`` attaches, ``parent_run_id`` nests): docs/training.md, "MLflow"."""

    enabled: bool = True
    tracking_uri: str | None = None
    experiment: str = "acfnet"
    run_name: str | None = None
    run_id: str | None = None
    parent_run_id: str | None = None
    tags: dict[str, str] = field(default_factory=dict)
    log_checkpoint: bool = True

    def validate(self, prefix: str = "tracking") -> None:
        """Raise ConfigError (``prefix.key``) for an invalid value."""
        check_fields(self, prefix)
        if not self.experiment:
            raise ConfigError(f"{prefix}.experiment", "must be a non-empty experiment name")
        if self.tracking_uri is not None and (problem := tracking_uri_problem(self.tracking_uri)):
            raise ConfigError(f"{prefix}.tracking_uri", problem)
        for key in self.tags:
            if len(key) > 250:
                raise ConfigError(f"{prefix}.tags.{key[:40]}", "tag names must be at most 250 characters")


#: URI schemes of the MLflow tracking stores (mlflow.tracking._tracking_service.utils): SQLAlchemy databases
#: (optionally ``+driver``), REST servers, Databricks / Unity Catalog, and the file store.
TRACKING_URI_SCHEMES = ("sqlite", "postgresql", "mysql", "mssql", "http", "https", "databricks", "databricks-uc",
                        "uc", "file")
_URI_SCHEME_RE = re.compile(r"^([A-Za-z][A-Za-z0-9.\-]*)(\+[A-Za-z0-9_]+)?:")


def tracking_uri_problem(uri: str) -> str | None:
    """None if MLflow has a tracking store for ``uri``'s scheme, else what is wrong and how to write it
    (the accepted forms: docs/configs.md, "The tracking URI"). A bare word or path is refused: MLflow would
    read it as a file store, which it no longer creates by default."""
    fix = ("use sqlite:///path/to/mlflow.db (a local database), http(s)://host:port (an MLflow server), "
           "or null for the default runs/mlflow.db")
    if not uri.strip():
        return f"must be a tracking URI or null, got an empty string; {fix}"
    if "\x00" in uri:
        return f"{uri!r} contains a NUL character; {fix}"
    if uri in ("databricks", "databricks-uc"):
        return None
    match = _URI_SCHEME_RE.match(uri)
    if match is None or len(match.group(1)) == 1:  # "C:\\..." is a Windows path, not a scheme
        return f"{uri!r} is not a URI (no scheme such as sqlite: or http:); {fix}"
    scheme = match.group(1).lower()
    if scheme not in TRACKING_URI_SCHEMES:
        known = ", ".join(f"{s}:" for s in TRACKING_URI_SCHEMES)
        hint = suggest(scheme, TRACKING_URI_SCHEMES)
        return f"{uri!r} has the scheme {scheme!r}{hint}, which MLflow has no tracking store for ({known}); {fix}"
    if scheme in ("http", "https") and not uri[match.end():].startswith("//"):
        return f"{uri!r} is not a server URI; write {scheme}://host:port"
    if scheme == "sqlite" and not uri.startswith("sqlite:///"):
        return f"{uri!r}: a SQLite URI is sqlite:/// followed by the database path (sqlite:////abs/mlflow.db)"
    return None


# ------------------------------------------------------------------------------------------- The experiment
def _default(section: str) -> Callable[[], Any]:
    """The default factory of a section class defined in another package (imported on first use)."""
    return lambda: _experiment_namespace()[section]()


@dataclass
class ExperimentConfig:
    """Everything one training / evaluation run needs; stored (as :func:`to_dict`) in every checkpoint.

    ``out_dir`` may contain ``{name}``; relative paths are relative to the working directory. It holds
    ``checkpoints/``, ``config.yaml`` (the resolved config), ``metrics.jsonl`` and evaluation outputs.
    """

    name: str = ""
    model: ModelConfig = field(default_factory=_default("ModelConfig"))
    loss: LossConfig = field(default_factory=_default("LossConfig"))
    data: DataConfig = field(default_factory=_default("DataConfig"))
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    out_dir: str = "runs/{name}"

    def validate(self) -> None:
        """Every section's ``validate(prefix)`` (first to last), then the cross-field rules; full dotted keys."""
        for section in ("model", "loss", "data", "train", "eval", "tracking"):
            getattr(self, section).validate(prefix=section)
        if not self.name or not re.match(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$", self.name):
            raise ConfigError("name", f"must be a non-empty name of letters, digits, '_', '-', '.', got {self.name!r}")
        try:
            self.out_dir.format(name=self.name)
        except (KeyError, IndexError, ValueError) as exc:
            raise ConfigError("out_dir", f"may only use the placeholder {{name}}: {exc}") from None
        _validate_cross_fields(self)

    def resolved_out_dir(self) -> Path:
        """``out_dir`` with ``{name}`` filled in (not resolved against the filesystem)."""
        return Path(self.out_dir.format(name=self.name))


def _validate_cross_fields(cfg: ExperimentConfig) -> None:
    """Rules that involve two sections (keys are full dotted paths)."""
    model, data, loss = cfg.model, cfg.data, cfg.loss
    if data.max_disp is not None and data.max_disp != model.max_disp:
        raise ConfigError(
            "data.max_disp",
            f"is {data.max_disp} but model.max_disp is {model.max_disp}; they must be equal (ground truth "
            "outside [0, D-1] is excluded with the model's D); remove data.max_disp to use the model's",
        )
    # One weight per output, and no focal weight (1 - P)^(-alpha) that overflows with the model's D: the
    # objective's own check (docs/conventions.md "Losses"), run here so it fails at configuration time.
    from acfnet.objective.config import check_against_model

    check_against_model(loss, model)
    if model.backbone == "psmnet":
        sizes = {"data.crop": tuple(data.crop)}
        if data.dataset == "synthetic":
            sizes["data.synthetic"] = (data.synthetic.height, data.synthetic.width)
        for key, (height, width) in sizes.items():
            if min(height, width) < model.spp_min_side:
                raise ConfigError(
                    "model.spp_pools",
                    f"the largest SPP pool ({max(model.spp_pools)}) exceeds the 1/4-resolution features of {key} "
                    f"({height}x{width} → {height // 4}x{width // 4}); use pools ≤ {min(height, width) // 4}",
                )


def _experiment_namespace() -> dict[str, Any]:
    """The section classes defined by other packages, imported on first use (keeps ``import`` cheap) and put
    into this module's namespace, where the schema (pydantic) resolves the hints of :class:`ExperimentConfig`."""
    from acfnet.data.config import DataConfig
    from acfnet.models.config import ModelConfig
    from acfnet.objective.config import LossConfig

    namespace = {"ModelConfig": ModelConfig, "LossConfig": LossConfig, "DataConfig": DataConfig}
    globals().update(namespace)
    return namespace


# ----------------------------------------------------------------------- YAML files, inheritance, overrides
def _read_yaml_mapping(path: Path) -> dict[str, Any]:
    from acfnet.yaml_io import load_yaml

    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise ConfigError("<file>", f"cannot read the config file: {reason}", str(path)) from None
    data = load_yaml(text, str(path))
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError("<yaml>", f"the top level must be a mapping of keys, got {type(data).__name__}", str(path))
    for key in data:
        if not isinstance(key, str):
            raise ConfigError(str(key), "keys must be strings", str(path))
    return data


def is_existing_file(path: Path) -> bool:
    """``path.is_file()``, but False (not an exception) for a name the OS refuses (too long, a NUL byte)."""
    try:
        return path.is_file()
    except (OSError, ValueError):
        return False


def _resolve_base(base: Any, child: Path) -> Path:
    if not isinstance(base, str) or not base or "\x00" in base:
        raise ConfigError("base", f"must be a file name (or a list of them), got {base!r}", str(child))
    candidate = (child.parent / base).resolve()
    if is_existing_file(candidate):
        return candidate
    shipped = SHIPPED_CONFIG_DIR / base
    if "/" not in base and is_existing_file(shipped):
        return shipped.resolve()
    also = "" if "/" in base else f" and the shipped {shipped}"
    raise ConfigError("base", f"base config {base!r} not found (looked for {candidate}{also})", str(child))


def deep_merge(base: Mapping[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    """Merge ``override`` into a copy of ``base``: mappings recursively, everything else replaced."""
    merged = dict(base)
    for key, value in override.items():
        both_mappings = isinstance(value, Mapping) and isinstance(merged.get(key), Mapping)
        merged[key] = deep_merge(merged[key], value) if both_mappings else value
    return merged


def _load_tree(path: Path, sources: Sources, chain: tuple[Path, ...]) -> dict[str, Any]:
    path = path.resolve()
    if path in chain:
        cycle = " -> ".join(str(p.name) for p in (*chain, path))
        raise ConfigError("base", f"inheritance cycle: {cycle}", str(chain[-1]))
    data = _read_yaml_mapping(path)
    bases = data.pop("base", None)
    tree: dict[str, Any] = {}
    if bases is not None:
        for base in bases if isinstance(bases, list) else [bases]:
            tree = deep_merge(tree, _load_tree(_resolve_base(base, path), sources, (*chain, path)))
    sources.record_tree(data, str(path))
    return deep_merge(tree, data)


def resolve_config_path(path: str | os.PathLike[str]) -> Path:
    """``path`` if it exists, else the shipped config of that name (``.yaml`` optional)."""
    candidate = Path(path)
    if is_existing_file(candidate):
        return candidate.resolve()
    name = candidate.name if candidate.suffix in (".yaml", ".yml") else f"{candidate.name}.yaml"
    shipped = SHIPPED_CONFIG_DIR / name
    if candidate.parent == Path(".") and is_existing_file(shipped):
        return shipped
    names = [p.stem for p in shipped_configs()]
    hint = suggest(Path(name).stem, names) if candidate.parent == Path(".") else ""
    raise ConfigError("<file>", f"config file not found{hint}; give a path or the name of a shipped config "
                      f"({', '.join(names)})", str(candidate))


def load_yaml_tree(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The merged plain dict of ``path`` and its bases (no overrides, no conversion)."""
    resolved = resolve_config_path(path)
    return _load_tree(resolved, Sources(str(resolved)), ())


def parse_override(text: str, origin: str | None = None) -> tuple[list[str], Any]:
    """``"train.lr=5e-4"`` → ``(["train", "lr"], 5e-4)``; the value is parsed as YAML (``null`` → None).
    Errors name ``origin`` (default: the command line)."""
    from acfnet.yaml_io import load_yaml

    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key or any(not part for part in key.split(".")):
        raise ConfigError(key or text, f"override {text!r} must look like key.sub=value (e.g. train.lr=5e-4)",
                          origin or "command line")
    origin = origin or f"command-line override {text!r}"
    try:
        value = load_yaml(raw, origin, key=key) if raw.strip() else None
    except ConfigError as exc:
        raise ConfigError(exc.key, f"cannot parse the value {raw!r} as YAML: {error_message(exc)}", origin) from None
    return key.split("."), value


def _apply_override(tree: dict[str, Any], parts: list[str], value: Any, origin: str, sources: Sources) -> None:
    """Set ``parts`` = ``value`` in ``tree`` and record ``origin`` as the source of the key, of the keys of a
    mapping value and of the sections the override created (an unknown ``train.bogus.x=1`` is blamed on the
    override, not on the file)."""
    if parts[0] == "base":
        raise ConfigError("base", "cannot be overridden on the command line; edit the file", origin)
    node = tree
    for depth, part in enumerate(parts[:-1], start=1):
        prefix = ".".join(parts[:depth])
        child = node.get(part)
        if child is None:
            child = node[part] = {}
            sources.by_key[prefix] = origin
        if not isinstance(child, dict):
            raise ConfigError(prefix, f"is a value ({child!r}), not a section; cannot set {'.'.join(parts)}", origin)
        node = child
    node[parts[-1]] = value
    sources.record_tree({".".join(parts): value}, origin)


def from_dict(cls: Any, data: Mapping[str, Any], *, source: str | None = None, prefix: str = "") -> Any:
    """Build section ``cls`` (any dataclass or pydantic model) from plain ``data`` with :func:`acfnet.schema.convert`.

    ``prefix`` is the dotted key of ``data`` (``"model"`` for a model section); ``source`` names where it came
    from. Raises one ConfigError naming the key, the source and the fix."""
    if cls is ExperimentConfig:
        _experiment_namespace()
    return convert(cls, data, prefix=prefix, sources=Sources(source))


def load_config(
    path: str | os.PathLike[str],
    overrides: Iterable[str] = (),
    *,
    override_origins: Mapping[str, str] | None = None,
) -> ExperimentConfig:
    """Load, merge, override, convert and validate a YAML experiment config.

    ``path`` is a file or the name of a shipped config (``sceneflow_acfnet_adaptive``). ``overrides`` are
    ``key.sub=value`` strings applied after inheritance. ``name`` defaults to the file's stem.
    ``override_origins`` maps an override's dotted key to where it really came from (the orchestrator
    passes ``"sweeps/sigma.yaml, grid.loss.sigma"``); errors name that instead of "command-line override".
    Raises :class:`acfnet.errors.ConfigError` naming the key and the file on any problem.
    """
    resolved = resolve_config_path(path)
    sources = Sources(str(resolved))
    tree = _load_tree(resolved, sources, ())
    for text in overrides:
        origin = (override_origins or {}).get(text.partition("=")[0].strip())
        parts, value = parse_override(text, origin)
        _apply_override(tree, parts, value, origin or f"command-line override {text!r}", sources)
    tree.setdefault("name", resolved.stem)
    _experiment_namespace()
    return convert(ExperimentConfig, tree, sources=sources)


# --------------------------------------------------------------------------------------------------- Output
def flatten(cfg: Any, prefix: str = "") -> dict[str, str]:
    """Dotted keys → string values (lists as JSON), e.g. ``{"train.lr": "0.001"}`` — for MLflow params."""
    tree = to_dict(cfg) if not isinstance(cfg, Mapping) else cfg
    flat: dict[str, str] = {}
    for key, value in tree.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, Mapping) and value:
            flat.update(flatten(value, f"{dotted}."))
        elif value is None or isinstance(value, (bool, list, dict)):
            flat[dotted] = json.dumps(value)  # null, true / false, lists and {} as JSON
        else:
            flat[dotted] = str(value)
    return flat


def dump_yaml(cfg: Any, path: str | os.PathLike[str]) -> Path:
    """Write the resolved config as YAML, atomically (temp file in the same folder, fsync, rename)."""
    import yaml

    return atomic_write_text(path, yaml.safe_dump(to_dict(cfg), sort_keys=False, default_flow_style=None))


def shipped_configs() -> list[Path]:
    """The shipped experiment configs (``acfnet/configs/*.yaml`` without the ``_base_*`` building blocks)."""
    return sorted(p for p in SHIPPED_CONFIG_DIR.glob("*.yaml") if not p.name.startswith("_"))
