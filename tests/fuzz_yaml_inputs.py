"""Seeded mutation fuzzing of the config and sweep loaders (used by tests/test_fuzz_yaml_loaders.py).

Each case takes a shipped experiment config (``acfnet/configs/*.yaml``) or sweep file (``sweeps/*.yaml``) and
applies one to three random mutations:

* tree level (on the parsed YAML, dumped again): delete a key, swap a value for one of another type (null,
  huge or negative numbers, nan / inf, long or empty strings, lists, mappings, booleans, numeric strings),
  misspell a key, add an unknown key, blow a sweep's grid up to 10^0 … 10^12 trials;
* text level (on the file's text): delete / insert / replace characters with YAML's special ones, delete,
  duplicate (→ duplicate keys), swap, indent or truncate lines, insert tags (``!!python/object``,
  ``!!binary``, ``!!set``, ``!!timestamp``), control characters and a BOM, an alias bomb, a recursive alias,
  deep nesting, a 5000-digit integer.

The loaders may only answer with a valid object (:class:`acfnet.config.ExperimentConfig`, or the expanded
and fully validated trials of a :class:`orchestrate.spec.SweepSpec`) or an :class:`acfnet.errors.ConfigError`.
Anything else is a failure, kept with the input that caused it.

Large run (the count and outcomes are recorded in docs/testing.md)::

    PYTHONPATH=$PWD nice -n 19 python -m tests.fuzz_yaml_inputs --cases 100000 --target config
    PYTHONPATH=$PWD nice -n 19 python -m tests.fuzz_yaml_inputs --cases 20000 --target sweep
"""

from __future__ import annotations

import argparse
import collections
import copy
import random
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

ROOT = Path(__file__).resolve().parents[1]
CONFIG_FILES = sorted((ROOT / "acfnet" / "configs").glob("*.yaml"))
SWEEP_FILES = sorted((ROOT / "sweeps").glob("*.yaml"))
#: A sweep case validates at most this many trial configs (the trial-count limit itself is fuzzed too).
FUZZ_MAX_TRIALS = 40

SPECIAL = [*":-[]{}&*!|>'\"%@`#,?\t\n ", "\x00", "\x07", "\ufeff", "\u2028", "é", "…"]
VALUES: list[Any] = [
    None, 0, -1, 1, 3, 7, 2**70, -(2**63), 1e308, -1e-308, float("nan"), float("inf"), -float("inf"), -0.0, 0.5,
    "", "x", "x" * 5000, "1e-3", "null", "[1, 2]", "cuda:99", "sqlite://", "ftp://x", "notauri", "../../etc", "a\x00b", "sqlite:///a\x00b",
    True, False, [], [1, 2], [[1]], ["a", None], {}, {"a": 1}, {"train": {"lr": 1}}, [0.8, 0.8],
]
TAG_LINES = [
    "x: !!python/object/apply:os.system ['echo pwned']", "x: !!binary aGVsbG8=", "x: !!set {a, b}",
    "x: !!timestamp 2001-12-14", "x: 2001-12-14", "x: !!omap [a: 1]", "x: !custom 3", "x: !!float abc",
    "%YAML 1.1", "--- ", "...", "x: ~", "x: 0x1F", "x: 0o17", "x: .inf", "x: 1_000", "<<: {lr: 1}",
]
BOMB = (
    'bomb0: &a0 ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]\n'
    + "".join(f"bomb{i}: &a{i} [{','.join([f'*a{i - 1}'] * 9)}]\n" for i in range(1, 9))
)


@dataclass
class FuzzReport:
    """Outcome counts of a fuzz run and the inputs of its failures (at most a few kept)."""

    cases: int = 0
    outcomes: collections.Counter = field(default_factory=collections.Counter)
    failures: list[tuple[str, str, str]] = field(default_factory=list)  # (file, input text, traceback)
    seconds: float = 0.0

    @property
    def failed(self) -> int:
        return sum(n for k, n in self.outcomes.items() if k.startswith("FAILURE"))


# ------------------------------------------------------------------------------------------------ mutations


def _paths(tree: Any, prefix: tuple = ()) -> list[tuple]:
    """Every key path into nested dicts / lists."""
    out = []
    if isinstance(tree, dict):
        for key, value in tree.items():
            out.append((*prefix, key))
            out.extend(_paths(value, (*prefix, key)))
    elif isinstance(tree, list):
        for i, value in enumerate(tree):
            out.append((*prefix, i))
            out.extend(_paths(value, (*prefix, i)))
    return out


def _parent(tree: Any, path: tuple) -> Any:
    node = tree
    for part in path[:-1]:
        node = node[part]
    return node


def _tree_delete(tree: dict, rng: random.Random) -> None:
    paths = _paths(tree)
    if paths:
        path = rng.choice(paths)
        _parent(tree, path).pop(path[-1])


def _tree_swap(tree: dict, rng: random.Random) -> None:
    paths = _paths(tree)
    if paths:
        path = rng.choice(paths)
        _parent(tree, path)[path[-1]] = copy.deepcopy(rng.choice(VALUES))


def _typo(word: str, rng: random.Random) -> str:
    if len(word) < 2:
        return word + "x"
    i = rng.randrange(len(word) - 1)
    op = rng.randrange(3)
    if op == 0:
        return word[:i] + word[i + 1] + word[i] + word[i + 2 :]
    if op == 1:
        return word[:i] + word[i + 1 :]
    return word[:i] + rng.choice("abcdefghijklmnopqrstuvwxyz_.") + word[i:]


def _tree_rename(tree: dict, rng: random.Random) -> None:
    paths = [p for p in _paths(tree) if isinstance(p[-1], str)]
    if paths:
        path = rng.choice(paths)
        parent = _parent(tree, path)
        parent[_typo(path[-1], rng)] = parent.pop(path[-1])


def _tree_add(tree: dict, rng: random.Random) -> None:
    sections = [()] + [p for p in _paths(tree) if isinstance(_parent(tree, (*p, None)), dict)]
    path = rng.choice(sections)
    node = tree
    for part in path:
        node = node[part]
    node[rng.choice(["bogus", "lr", "train", "grid", "max_trials", "base", "smoke", "seed", "x.y"])] = copy.deepcopy(
        rng.choice(VALUES)
    )


def _tree_huge_grid(tree: dict, rng: random.Random) -> None:
    axes = rng.randint(1, 6)
    per_axis = rng.choice([1, 2, 3, 10, 50, 100])
    keys = ["loss.sigma", "loss.alpha", "loss.eps", "loss.lambda_conf", "loss.lambda_reg", "loss.s"]
    tree["grid"] = {keys[i]: [round(0.1 * (j + 1), 3) for j in range(per_axis)] for i in range(axes)}
    tree.pop("zip", None)
    if rng.random() < 0.3:
        tree["max_trials"] = rng.choice([1, 10, 10**6, 0, -5, "many", 2**70])
    if rng.random() < 0.3:
        tree["seeds"] = list(range(rng.choice([1, 5, 100])))


TREE_MUTATIONS: list[Callable[[dict, random.Random], None]] = [_tree_delete, _tree_swap, _tree_rename, _tree_add]


def _text_mutation(text: str, rng: random.Random) -> str:
    lines = text.split("\n")
    op = rng.randrange(14)
    pos = rng.randrange(len(text) + 1)
    line = rng.randrange(len(lines))
    if op == 0:
        return text[:pos] + text[pos + 1 :]
    if op == 1:
        return text[:pos] + rng.choice(SPECIAL) + text[pos:]
    if op == 2:
        return text[:pos] + rng.choice(SPECIAL) + text[pos + 1 :]
    if op == 3:
        del lines[line]
    elif op == 4:  # duplicate a line: duplicate keys
        lines.insert(line, lines[line])
    elif op == 5:
        other = rng.randrange(len(lines))
        lines[line], lines[other] = lines[other], lines[line]
    elif op == 6:
        lines[line] = rng.choice(["  ", "\t", "    "]) + lines[line]
    elif op == 7:
        return text[:pos]
    elif op == 8:
        lines.insert(line, rng.choice(TAG_LINES))
    elif op == 9:
        return text + "\n" + BOMB
    elif op == 10:
        return text + "\nrec: &r [1, *r]\n"
    elif op == 11:
        depth = rng.choice([10, 60, 300])  # deeper: see test_deep_nesting_is_refused
        return text + "\ndeep: " + "[" * depth + "1" + "]" * depth + "\n"
    elif op == 12:
        lines.insert(line, "x: " + "7" * rng.choice([10, 5000]))
    else:  # anchor a top-level section and reuse it under another name
        tops = [i for i, ln in enumerate(lines) if ln and not ln[0].isspace() and ln.rstrip().endswith(":")]
        if tops:
            i = rng.choice(tops)
            name = lines[i].rstrip()[:-1]
            lines[i] = f"{name}: &sec"
            lines.append(f"{rng.choice(['train', 'copy', 'overrides', 'smoke', name])}: *sec")
    return "\n".join(lines)


def mutate(text: str, rng: random.Random, *, sweep: bool) -> str:
    """One to three random mutations of the YAML ``text`` (see the module docstring)."""
    for _ in range(rng.randint(1, 3)):
        use_tree = rng.random() < 0.5
        tree = None
        if use_tree:
            from acfnet.errors import ConfigError
            from acfnet.yaml_io import load_yaml

            try:  # the strict loader: a plain safe_load of a mutated text may be an alias bomb
                tree = load_yaml(text, None)
            except ConfigError:
                tree = None
        if isinstance(tree, dict):
            mutations = TREE_MUTATIONS + ([_tree_huge_grid] if sweep else [])
            rng.choice(mutations)(tree, rng)
            try:
                text = yaml.safe_dump(tree, sort_keys=False, allow_unicode=True)
            except (yaml.YAMLError, RecursionError, ValueError):
                text = _text_mutation(text, rng)
        else:
            text = _text_mutation(text, rng)
    return text


# ------------------------------------------------------------------------------------------------ loaders


def check_config(path: Path) -> str:
    """``valid`` or ``ConfigError``; anything else propagates."""
    from acfnet.config import ExperimentConfig, load_config
    from acfnet.errors import ConfigError

    try:
        cfg = load_config(path)
    except ConfigError:
        return "ConfigError"
    assert isinstance(cfg, ExperimentConfig)
    return "valid"


def check_sweep(path: Path, smoke: bool, max_trials: int | None) -> str:
    """``valid`` (every trial config resolved), ``valid spec`` (more than FUZZ_MAX_TRIALS trials, allowed by a
    raised limit: not expanded, to keep a case fast) or ``ConfigError``; anything else propagates."""
    from acfnet.errors import ConfigError
    from orchestrate.spec import SweepSpec, count_trials, expand_trials, load_sweep, resolve_trial_configs

    try:
        spec = load_sweep(path, smoke=smoke, max_trials=max_trials)
        assert isinstance(spec, SweepSpec)
        if count_trials(spec.axes, spec.seeds) > FUZZ_MAX_TRIALS:  # e.g. 'max_trials: 2**70' let 10^12 through
            return "valid spec"
        resolve_trial_configs(spec, expand_trials(spec), check_data=False)
    except ConfigError:
        return "ConfigError"
    return "valid"


def run_fuzz(cases: int, seed: int = 0, target: str = "both", keep_failures: int = 5,
             progress: Callable[[FuzzReport], None] | None = None) -> FuzzReport:
    """Run ``cases`` mutated inputs (config and/or sweep files, alternating) and count the outcomes."""
    report = FuzzReport()
    start = time.perf_counter()
    targets = ["config", "sweep"] if target == "both" else [target]
    with tempfile.TemporaryDirectory(prefix="acfnet-fuzz-") as tmp:
        folder = Path(tmp)
        for i in range(cases):
            rng = random.Random(seed * 1_000_003 + i)
            kind = targets[i % len(targets)]
            source = rng.choice(CONFIG_FILES if kind == "config" else SWEEP_FILES)
            text = mutate(source.read_text(encoding="utf-8"), rng, sweep=kind == "sweep")
            path = folder / f"case-{source.name}"
            path.write_text(text, encoding="utf-8", errors="surrogatepass")
            try:
                if kind == "config":
                    outcome = check_config(path)
                else:
                    limit = FUZZ_MAX_TRIALS if rng.random() < 0.5 else None  # --max-trials, or the file's
                    outcome = check_sweep(path, smoke=rng.random() < 0.7, max_trials=limit)
            except Exception as exc:  # a failure of the loaders: anything but ConfigError
                outcome = f"FAILURE {type(exc).__name__}"
                if len(report.failures) < keep_failures:
                    report.failures.append((source.name, text, traceback.format_exc()))
            report.outcomes[f"{kind}: {outcome}"] += 1
            report.cases += 1
            if progress is not None and report.cases % 1000 == 0:
                report.seconds = time.perf_counter() - start
                progress(report)
    report.seconds = time.perf_counter() - start
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--target", choices=("config", "sweep", "both"), default="both")
    args = parser.parse_args(argv)

    def show(report: FuzzReport) -> None:
        print(f"{report.cases} cases in {report.seconds:.0f} s: {dict(sorted(report.outcomes.items()))}", flush=True)

    report = run_fuzz(args.cases, args.seed, args.target, progress=show)
    show(report)
    for name, text, trace in report.failures:
        print(f"--- failure on a mutation of {name}:\n{text[:3000]}\n{trace}", file=sys.stderr)
    return 1 if report.failed else 0


if __name__ == "__main__":
    sys.exit(main())
