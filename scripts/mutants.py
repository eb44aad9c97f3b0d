"""Mutation testing of the modules where a silent error changes a number: ``make mutants``.

``python scripts/mutants.py [--seed 0] [--max-mutants 80] [--jobs 2] [--budget-min 15] [--json FILE]``

What it does, in order:

1. **Generates** every mutant of the functions listed in :data:`TARGETS` (a fixed list, documented below and
   in ``docs/testing.md``) by parsing each file with :mod:`ast` and applying standard operators to each site:

   ===================  ==========================================================================
   ``compare``          ``<`` ↔ ``<=``, ``>`` ↔ ``>=``, ``==`` ↔ ``!=``, ``is`` ↔ ``is not``, ``in`` ↔ ``not in``
   ``binop``            ``+`` ↔ ``-``, ``*`` ↔ ``/``, ``//`` → ``/``, ``**`` → ``*``, ``&`` ↔ ``|`` (also ``+=`` …)
   ``boolop``           ``and`` ↔ ``or``
   ``unary``            ``-x`` → ``x``, ``not x`` → ``x``, ``~m`` → ``m``
   ``constant``         a number ``0`` → ``1``, ``1`` → ``0``, ``n`` → ``n + 1``; ``True`` ↔ ``False``
   ``return``           ``return <expr>`` → ``return None``
   ``call``             a call statement (``f(...)`` on its own line) → ``pass``
   ===================  ==========================================================================

   Docstrings, other strings, annotations and default arguments are left alone. Each mutant is a source
   text edit (the site's span replaced, parenthesised), checked to parse to exactly the mutated tree.
2. **Samples** them deterministically (``--seed``; stratified per file, in proportion to its mutant count, at
   least :data:`MIN_PER_FILE` each) down to ``--max-mutants``, and adds the :data:`KNOWN` cases (bugs that once
   passed the suite: they must stay killed).
3. **Runs** each mutant in a private copy of the repository (the working tree is never modified): the mutated
   file is written into the copy and that target's covering tests run there with ``PYTHONPATH`` at the copy,
   ``pytest -x -q -m "not slow and not ray"`` and a per-mutant timeout (3× the unmutated run + 20 s). A
   failing test kills the mutant; so does a timeout (reported apart); passing tests mean it survived.
   The unmutated tests run first in each copy and must pass. ``--jobs`` copies run side by side (1 torch
   thread each); no new mutant starts after ``--budget-min`` minutes (those left are reported as not run).
4. **Prints** the kill rate, per file and overall, and every survivor as ``file:line (function, operator)``
   with its diff; ``--json`` writes the same as data. Exit status 0 unless a run could not be made (baseline
   failing, a known case that no longer applies); the kill rate is a measurement, not a gate.

The result and the survivors judged equivalent (with the reason) are recorded in ``docs/testing.md``,
section "Mutation testing". Needs only the standard library (and the project's test dependencies to run).
"""

from __future__ import annotations

import argparse
import ast
import difflib
import json
import os
import random
import shutil
import subprocess
import sys
import tempfile
import time
from collections import Counter, defaultdict
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MIN_PER_FILE = 2
PYTEST_ARGS = ("-x", "-q", "-p", "no:cacheprovider", "-m", "not slow and not ray")


@dataclass(frozen=True)
class Target:
    """A file, the functions of it to mutate (``name`` or ``Class.method``) and the tests that cover them."""

    path: str
    functions: tuple[str, ...]
    tests: tuple[str, ...]


_FUNCTIONAL_TESTS = ("tests/reference_vs_torch/test_validity_edges.py",
                     "tests/reference_vs_torch/test_band_sizes.py",
                     "tests/reference_vs_torch/test_losses_equivalence.py",
                     "tests/reference_vs_torch/test_fused_output_loss.py",
                     "tests/reference_vs_torch/test_properties.py",
                     "tests/reference_vs_torch/test_metrics_and_hyper.py",
                     "tests/models/test_losses.py")
_HEAD_TESTS = ("tests/models/test_sigma_value.py", "tests/models/test_upsample_edges.py",
               "tests/models/test_upsample.py", "tests/models/test_stereo.py")
_CHECKPOINT_TESTS = ("tests/engine/test_checkpoint.py", "tests/engine/test_resume_rng.py",
                     "tests/engine/test_trainer_loop.py")
_SWEEP_TESTS = ("tests/orchestrate/test_rerun_failed.py", "tests/orchestrate/test_trial_plan.py",
                "tests/orchestrate/test_spec.py")

#: The mutated functions: the numerical core (torch functional layer and its NumPy oracle), the model's
#: full-resolution heads and upsampling, evaluation metrics / sparsification / occlusion / colour maps,
#: disparity file I/O, checkpoints and RNG state, and the sweep's bookkeeping. Left out on purpose: CLIs,
#: benchmarks, plotting layout, logging and error-message text.
TARGETS: tuple[Target, ...] = (
    Target("acfnet/functional/disparity.py", ("valid_mask", "disparity_candidates", "exp_floor", "band_softmax",
                                               "band_soft_argmin", "soft_argmin"), _FUNCTIONAL_TESTS),
    Target("acfnet/functional/labels.py", ("unimodal_labels", "adaptive_sigma"), _FUNCTIONAL_TESTS),
    Target("acfnet/functional/losses.py", ("band_labels", "focal_sigma_grad", "_band_loss_and_grads",
                                            "_StereoFocalLoss.forward", "_StereoFocalLoss.backward",
                                            "prepare_focal_inputs", "stereo_focal_loss", "smooth_l1_value",
                                            "smooth_l1_slope", "smooth_l1_loss", "confidence_loss"), _FUNCTIONAL_TESTS),
    Target("acfnet/objective/output.py", ("_FusedCostLoss.forward", "_FusedCostLoss.backward",
                                          "fused_output_loss"), _FUNCTIONAL_TESTS),
    Target("acfnet/objective/sigma.py", ("sigma_from_logit",), _FUNCTIONAL_TESTS + _HEAD_TESTS),
    Target("acfnet/reference/torch_composed.py", ("stereo_focal_loss_composed", "output_loss", "multi_level_loss"),
           _FUNCTIONAL_TESTS),
    Target("acfnet/functional/metrics.py", ("_errors", "_mean", "epe", "bad_pixel_rate", "d1_rate"),
           ("tests/reference_vs_torch/test_metrics_and_hyper.py", "tests/evaluation/test_benchmarks.py")),
    Target("acfnet/reference/disparity.py", ("valid_mask", "softmax", "log_softmax", "soft_argmin"),
           _FUNCTIONAL_TESTS),
    Target("acfnet/reference/labels.py", ("unimodal_labels", "adaptive_sigma"), _FUNCTIONAL_TESTS),
    Target("acfnet/reference/losses.py", ("one_minus", "stereo_focal_loss", "smooth_l1", "smooth_l1_loss",
                                           "log_sigmoid", "confidence_loss", "output_loss", "multi_level_loss"),
           _FUNCTIONAL_TESTS),
    Target("acfnet/reference/metrics.py", ("_errors", "epe", "bad_pixel_rate", "d1_rate"),
           ("tests/reference_vs_torch/test_metrics_and_hyper.py", "tests/evaluation/test_benchmarks.py")),
    Target("acfnet/reference/hyper.py", ("max_focal_weight", "validate_loss_hyperparameters"),
           ("tests/reference_vs_torch/test_metrics_and_hyper.py", "tests/reference_vs_torch/test_validity_edges.py",
            "tests/models/test_losses.py")),
    Target("acfnet/models/heads.py", ("_transposed_conv_rows", "bilinear_kernel_", "TransposedConvUpsample.output_size",
                                      "TransposedConvUpsample.upsample_rows", "ConfidenceNet.forward"), _HEAD_TESTS),
    Target("acfnet/models/upsample.py", ("axis_taps", "_chunk_length",
                                         "window_matrix_index", "window_matrix", "_band_pieces",
                                         "_WindowMatmulDeconv.forward", "_WindowMatmulDeconv.backward", "_window",
                                         "_target", "_band_starts", "FastDeconvUpsample.output_size",
                                         "FastDeconvUpsample._rows_per_band", "FastDeconvUpsample._aligned_rows",
                                         "FastDeconvUpsample.upsample_rows", "FastDeconvUpsample.forward",
                                         "_linear_source", "TrilinearUpsample.output_size",
                                         "TrilinearUpsample.forward", "TrilinearUpsample.upsample_rows"),
           ("tests/models/test_upsample_edges.py", "tests/models/test_upsample.py", "tests/models/test_stereo.py")),
    Target("acfnet/evaluation/pixel_stats.py", ("absolute_error", "bad_pixel_mask", "d1_outlier_mask",
                                                "RegionStatistics.metrics", "region_statistics"),
           ("tests/evaluation/test_benchmarks.py",)),
    Target("acfnet/evaluation/benchmarks.py", ("MetricAccumulator.scored_mask",
                                               "MetricAccumulator.update", "MetricAccumulator._update_one",
                                               "MetricAccumulator._region_metrics", "MetricAccumulator.compute",
                                               "MetricAccumulator._aliases"),
           ("tests/evaluation/test_metric_edges.py", "tests/evaluation/test_benchmarks.py",
            "tests/evaluation/test_run.py")),
    Target("acfnet/evaluation/sparsification.py", ("_curve_from_order_keys", "sparsification_curve", "oracle_curve",
                                                   "random_curve", "area_between", "fraction_to_halve_epe",
                                                   "sparsification", "SparsificationAccumulator.update",
                                                   "SparsificationAccumulator.pairs",
                                                   "SparsificationAccumulator.compute"),
           ("tests/evaluation/test_metric_edges.py", "tests/evaluation/test_sparsification.py",
            "tests/evaluation/test_benchmarks.py")),
    Target("acfnet/evaluation/occlusion.py", ("occlusion_from_disparities_np", "occlusion_from_disparities_torch",
                                              "occlusion_from_disparities"), ("tests/evaluation/test_occlusion.py",)),
    Target("acfnet/evaluation/colormaps.py", ("disp_to_color", "d1_normalised_error", "disp_error_image",
                                              "sigma_to_gray"),
           ("tests/evaluation/test_metric_edges.py", "tests/evaluation/test_colormaps.py")),
    Target("acfnet/data/io.py", ("_pfm_tokens", "read_pfm", "write_pfm", "read_kitti_disparity",
                                 "write_kitti_disparity", "_read_pfm_disparity", "read_middlebury_disparity",
                                 "read_middlebury_nocc_mask", "_calib_number", "_parse_calib_value",
                                 "read_middlebury_calib", "read_disparity"),
           ("tests/data/test_io_edges.py", "tests/data/test_io.py", "tests/data/test_bad_input.py")),
    Target("acfnet/engine/checkpoint.py", ("save_checkpoint", "verify_checkpoint", "load_checkpoint",
                                           "step_checkpoint_name", "list_step_checkpoints", "scan_step_checkpoints",
                                           "prune_step_checkpoints", "capture_rng_state", "restore_rng_state",
                                           "extract_model_state"), _CHECKPOINT_TESTS),
    Target("orchestrate/sweep.py", ("run_sweep",), _SWEEP_TESTS),
    Target("orchestrate/tune_record.py", ("RecordedTrial.finished", "check_unchanged", "trial_outcome"),
           _SWEEP_TESTS),
    Target("orchestrate/spec.py", ("trial_id_for", "expand_trials", "wiring_overrides"), _SWEEP_TESTS),
)


@dataclass(frozen=True)
class Known:
    """A hand-written mutant that once passed the whole suite (issue #17): ``old`` → ``new`` in ``path``."""

    name: str
    path: str
    old: str
    new: str
    tests: tuple[str, ...]


KNOWN: tuple[Known, ...] = (
    Known("σ = s·f + ε instead of s·(1 − f) + ε", "acfnet/objective/sigma.py",
          "adaptive_sigma(torch.sigmoid(logit), s, eps)",
          "adaptive_sigma(1.0 - torch.sigmoid(logit), s, eps)", _HEAD_TESTS),
    Known("validity `< D` instead of `<= D - 1`", "acfnet/functional/disparity.py",
          "(disp_gt <= max_disp - 1)", "(disp_gt < max_disp)", _FUNCTIONAL_TESTS),
    Known("resume skips the NumPy generator", "acfnet/engine/trainer.py",
          'restore_rng_state(payload["rng"])',
          'restore_rng_state({**payload["rng"], "numpy": capture_rng_state()["numpy"]})', _CHECKPOINT_TESTS),
    Known("a trial that exhausted its retries counts as finished", "orchestrate/tune_record.py",
          'return TrialOutcome("failed", value, error=error, curve=curve)',
          'return TrialOutcome("finished", value, error=error, curve=curve)', _SWEEP_TESTS),
    Known("failed trials are skipped on a rerun", "orchestrate/tune_record.py",
          'return self.status == "TERMINATED"',
          'return self.status in ("TERMINATED", "ERROR")', _SWEEP_TESTS),
    Known("the per-trial seed override is dropped", "orchestrate/spec.py",
          '"out_dir": str(plan.out_dir), "train.seed": plan.seed}',
          '"out_dir": str(plan.out_dir)}', _SWEEP_TESTS),
)


@dataclass
class Mutant:
    """One mutant: where, which operator, and the full mutated source of its file."""

    path: str
    function: str
    line: int
    operator: str
    diff: str
    source: str = field(repr=False)
    tests: tuple[str, ...] = ()
    known: str | None = None

    @property
    def key(self) -> str:
        return f"{self.path}:{self.line} {self.function} [{self.operator}]"


# --------------------------------------------------------------------------------------------- generation

_COMPARE_SWAP = {ast.Lt: ast.LtE, ast.LtE: ast.Lt, ast.Gt: ast.GtE, ast.GtE: ast.Gt, ast.Eq: ast.NotEq,
                 ast.NotEq: ast.Eq, ast.Is: ast.IsNot, ast.IsNot: ast.Is, ast.In: ast.NotIn, ast.NotIn: ast.In}
_BINOP_SWAP = {ast.Add: ast.Sub, ast.Sub: ast.Add, ast.Mult: ast.Div, ast.Div: ast.Mult, ast.FloorDiv: ast.Div,
               ast.Pow: ast.Mult, ast.BitAnd: ast.BitOr, ast.BitOr: ast.BitAnd}
_UNARY_REMOVE = (ast.USub, ast.Not, ast.Invert)


@dataclass
class _Site:
    """A node that can be replaced: its parent slot, and the replacement nodes with operator names."""

    parent: ast.AST
    field_name: str
    index: int | None
    node: ast.AST
    replacements: list[tuple[str, ast.AST]]


def _replacements(node: ast.AST) -> list[tuple[str, ast.AST]]:
    """The mutated versions of ``node`` (sharing its children), each with its operator's name."""
    out: list[tuple[str, ast.AST]] = []
    if isinstance(node, ast.Compare):
        for i, op in enumerate(node.ops):
            swap = _COMPARE_SWAP.get(type(op))
            if swap is not None:
                ops = list(node.ops)
                ops[i] = swap()
                out.append(("compare", ast.Compare(left=node.left, ops=ops, comparators=node.comparators)))
    elif isinstance(node, ast.BinOp):
        swap = _BINOP_SWAP.get(type(node.op))
        if swap is not None:
            out.append(("binop", ast.BinOp(left=node.left, op=swap(), right=node.right)))
    elif isinstance(node, ast.AugAssign):
        swap = _BINOP_SWAP.get(type(node.op))
        if swap is not None:
            out.append(("binop", ast.AugAssign(target=node.target, op=swap(), value=node.value)))
    elif isinstance(node, ast.BoolOp):
        other = ast.Or() if isinstance(node.op, ast.And) else ast.And()
        out.append(("boolop", ast.BoolOp(op=other, values=node.values)))
    elif isinstance(node, ast.UnaryOp) and isinstance(node.op, _UNARY_REMOVE):
        out.append(("unary", node.operand))
    elif isinstance(node, ast.Constant):
        value = node.value
        if isinstance(value, bool):
            out.append(("constant", ast.Constant(value=not value)))
        elif isinstance(value, (int, float)):
            new = 1 if value == 0 else 0 if value == 1 else value + 1
            out.append(("constant", ast.Constant(value=type(value)(new))))
    elif isinstance(node, ast.Return):
        if node.value is not None and not (isinstance(node.value, ast.Constant) and node.value.value is None):
            out.append(("return", ast.Return(value=ast.Constant(value=None))))
    elif isinstance(node, ast.Expr) and isinstance(node.value, ast.Call):
        out.append(("call", ast.Pass()))
    return out


_SKIP_FIELDS = frozenset({"annotation", "returns", "decorator_list", "type_comment"})


def _children(node: ast.AST) -> Iterator[tuple[str, int | None, ast.AST]]:
    """``(field, index, child)`` of every child node, skipping annotations, decorators and argument defaults."""
    for name, value in ast.iter_fields(node):
        if name in _SKIP_FIELDS or (name == "args" and isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef,
                                                                          ast.Lambda))):
            continue
        if isinstance(value, list):
            for i, item in enumerate(value):
                if isinstance(item, ast.AST):
                    yield name, i, item
        elif isinstance(value, ast.AST):
            yield name, None, value


def _is_docstring(node: ast.AST, parent: ast.AST, index: int | None) -> bool:
    return (index == 0 and isinstance(parent, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef))
            and isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant)
            and isinstance(node.value.value, str))


def _sites(function: ast.AST) -> list[_Site]:
    """Every mutable site inside a function's body (nested functions included), in source order."""
    sites: list[_Site] = []

    def visit(parent: ast.AST) -> None:
        for name, index, child in _children(parent):
            if _is_docstring(child, parent, index) or isinstance(child, ast.JoinedStr):
                continue
            if parent is function and name != "body":
                continue
            replacements = _replacements(child)
            if replacements:
                sites.append(_Site(parent, name, index, child, replacements))
            visit(child)

    visit(function)
    return sites


def find_functions(tree: ast.Module, names: Sequence[str]) -> dict[str, ast.AST]:
    """``{qualified name: FunctionDef}`` of module-level functions and methods (``Class.method``) in ``names``."""
    found: dict[str, ast.AST] = {}
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.name in names:
            found[node.name] = node
        elif isinstance(node, ast.ClassDef):
            for item in node.body:
                qualname = f"{node.name}.{item.name}" if isinstance(item, (ast.FunctionDef,
                                                                          ast.AsyncFunctionDef)) else None
                if qualname in names:
                    found[qualname] = item
    return found


def _line_offsets(source_bytes: bytes) -> list[int]:
    offsets, total = [0], 0
    for line in source_bytes.splitlines(keepends=True):
        total += len(line)
        offsets.append(total)
    return offsets


def _set_slot(site: _Site, node: ast.AST) -> None:
    if site.index is None:
        setattr(site.parent, site.field_name, node)
    else:
        getattr(site.parent, site.field_name)[site.index] = node


def _render(source: str, function: ast.AST, qualname: str, site: _Site, new: ast.AST) -> str | None:
    """The source with ``site`` replaced by ``new``, or None if the edit does not parse to the mutated tree.

    Only ``function`` (``qualname``) can differ, as the text outside the site's span is unchanged.
    """
    data = source.encode("utf-8")
    offsets = _line_offsets(data)
    node = site.node
    start = offsets[node.lineno - 1] + node.col_offset                              # col offsets are in bytes
    stop = offsets[node.end_lineno - 1] + node.end_col_offset                        # type: ignore[operator]
    text = ast.unparse(new)
    if isinstance(new, ast.expr):
        text = f"({text})"
    mutated = (data[:start] + text.encode("utf-8") + data[stop:]).decode("utf-8")
    _set_slot(site, new)
    try:
        expected = ast.dump(function)
    finally:
        _set_slot(site, node)
    try:
        parsed = find_functions(ast.parse(mutated), [qualname]).get(qualname)
    except SyntaxError:
        return None
    return mutated if parsed is not None and ast.dump(parsed) == expected else None


def _diff(path: str, before: str, after: str) -> str:
    lines = difflib.unified_diff(before.splitlines(), after.splitlines(), f"a/{path}", f"b/{path}", n=0,
                                 lineterm="")
    return "\n".join(line for line in lines if not line.startswith(("---", "+++")))


def generate(path: str, source: str, functions: Sequence[str], tests: tuple[str, ...] = ()) -> list[Mutant]:
    """Every mutant of ``functions`` in ``source`` (the text of ``path``), in source order."""
    tree = ast.parse(source)
    found = find_functions(tree, functions)
    mutants = []
    for qualname, function in found.items():
        for site in _sites(function):
            for operator, new in site.replacements:
                mutated = _render(source, function, qualname, site, new)
                if mutated is None or mutated == source:
                    continue
                mutants.append(Mutant(path=path, function=qualname, line=site.node.lineno, operator=operator,
                                      diff=_diff(path, source, mutated), source=mutated, tests=tests))
    return mutants


def missing_functions(source: str, functions: Sequence[str]) -> list[str]:
    return sorted(set(functions) - set(find_functions(ast.parse(source), functions)))


def known_mutant(case: Known, root: Path = ROOT) -> Mutant:
    """The mutant of a :data:`KNOWN` case; raises ValueError if its text no longer occurs exactly once."""
    source = (root / case.path).read_text(encoding="utf-8")
    count = source.count(case.old)
    if count != 1:
        raise ValueError(f"known mutant {case.name!r}: {case.old!r} occurs {count} times in {case.path} "
                         "(update KNOWN in scripts/mutants.py)")
    mutated = source.replace(case.old, case.new)
    line = source[: source.index(case.old)].count("\n") + 1
    return Mutant(path=case.path, function="(known)", line=line, operator="known",
                  diff=_diff(case.path, source, mutated), source=mutated, tests=case.tests, known=case.name)


def sample(mutants: Sequence[Mutant], count: int, seed: int) -> list[Mutant]:
    """A deterministic stratified sample: per file in proportion to its mutants, at least MIN_PER_FILE."""
    by_file: dict[str, list[Mutant]] = defaultdict(list)
    for mutant in mutants:
        by_file[mutant.path].append(mutant)
    total = len(mutants)
    if count >= total:
        return list(mutants)
    rng = random.Random(seed)
    chosen: list[Mutant] = []
    for path in sorted(by_file):
        group = by_file[path]
        share = max(MIN_PER_FILE, round(count * len(group) / total))
        chosen.extend(rng.sample(group, min(share, len(group))))
    rng.shuffle(chosen)
    return chosen


def all_mutants(root: Path = ROOT) -> tuple[list[Mutant], list[str]]:
    """Every generated mutant of :data:`TARGETS`, and warnings for listed functions that do not exist."""
    mutants: list[Mutant] = []
    warnings = []
    for target in TARGETS:
        source = (root / target.path).read_text(encoding="utf-8")
        for name in missing_functions(source, target.functions):
            warnings.append(f"{target.path}: no function {name!r} (update TARGETS in scripts/mutants.py)")
        mutants.extend(generate(target.path, source, target.functions, target.tests))
    return mutants, warnings


# --------------------------------------------------------------------------------------------- running


def _repo_files(root: Path) -> list[str]:
    """Tracked and untracked-but-not-ignored files (the working tree as it is, uncommitted edits included)."""
    out = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=root, capture_output=True,
                         text=True, check=True).stdout
    return [line for line in out.splitlines() if line and (root / line).is_file()]


def make_copy(root: Path, dest: Path) -> Path:
    for name in _repo_files(root):
        target = dest / name
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(root / name, target)
    return dest


@dataclass
class Outcome:
    key: str
    status: str  # killed | survived | timeout | not run
    seconds: float
    path: str
    line: int
    function: str
    operator: str
    diff: str
    known: str | None = None
    failing: str = ""


def _run_tests(copy: Path, tests: Sequence[str], timeout: float) -> tuple[str, float, str]:
    """Run ``tests`` in ``copy``: ("passed" | "failed" | "timeout", seconds, first failing test line)."""
    env = {**os.environ, "PYTHONPATH": str(copy), "PYTHONDONTWRITEBYTECODE": "1", "OMP_NUM_THREADS": "1",
           "MKL_NUM_THREADS": "1"}
    shutil.rmtree(copy / ".hypothesis", ignore_errors=True)  # no example database carried between mutants
    tick = time.perf_counter()
    try:
        proc = subprocess.run([sys.executable, "-m", "pytest", *PYTEST_ARGS, *tests], cwd=copy, env=env,
                              capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return "timeout", time.perf_counter() - tick, ""
    seconds = time.perf_counter() - tick
    if proc.returncode == 5:
        raise RuntimeError(f"no tests collected from {tests}")
    first = next((line for line in proc.stdout.splitlines() if line.startswith(("FAILED", "ERROR"))), "")
    return ("passed" if proc.returncode == 0 else "failed"), seconds, first


class Runner:
    """``jobs`` private copies of the repository; each runs one mutant at a time."""

    def __init__(self, root: Path, jobs: int, workdir: Path) -> None:
        self.root = root
        self.copies = [make_copy(root, workdir / f"copy{i}") for i in range(jobs)]
        self.free = list(self.copies)
        self.baseline: dict[tuple[str, ...], float] = {}

    def check_baseline(self, groups: Sequence[tuple[str, ...]]) -> None:
        """The unmutated tests pass (in every copy, one group each round); their time sets the timeouts."""
        def one(args: tuple[Path, tuple[str, ...]]) -> tuple[tuple[str, ...], str, float, str]:
            copy, tests = args
            status, seconds, first = _run_tests(copy, tests, timeout=1800)
            return tests, status, seconds, first

        work = [(self.copies[i % len(self.copies)], g) for i, g in enumerate(groups)]
        with ThreadPoolExecutor(len(self.copies)) as pool:
            for tests, status, seconds, first in pool.map(one, work):
                if status != "passed":
                    raise RuntimeError(f"the unmutated tests fail ({first or status}): {' '.join(tests)}")
                self.baseline[tests] = seconds
                print(f"  baseline {seconds:6.1f} s  {' '.join(Path(t).name for t in tests)}", flush=True)

    def run(self, mutant: Mutant) -> Outcome:
        copy = self.free.pop()
        target = copy / mutant.path
        original = target.read_bytes()
        try:
            target.write_text(mutant.source, encoding="utf-8")
            timeout = 3 * self.baseline[mutant.tests] + 20
            status, seconds, first = _run_tests(copy, mutant.tests, timeout)
        finally:
            target.write_bytes(original)
            self.free.append(copy)
        verdict = {"passed": "survived", "failed": "killed", "timeout": "timeout"}[status]
        return Outcome(key=mutant.key, status=verdict, seconds=seconds, path=mutant.path, line=mutant.line,
                       function=mutant.function, operator=mutant.operator, diff=mutant.diff, known=mutant.known,
                       failing=first)


def _not_run(mutant: Mutant) -> Outcome:
    return Outcome(key=mutant.key, status="not run", seconds=0.0, path=mutant.path, line=mutant.line,
                   function=mutant.function, operator=mutant.operator, diff=mutant.diff, known=mutant.known)


def report(outcomes: Sequence[Outcome], generated: int, wall_s: float, stream: object = sys.stdout) -> dict:
    """Print the kill rate per file and overall, and every survivor with its diff; returns the summary."""
    generated_mutants = [o for o in outcomes if o.known is None]
    ran = [o for o in generated_mutants if o.status != "not run"]
    killed = [o for o in ran if o.status in ("killed", "timeout")]
    rate = len(killed) / len(ran) if ran else float("nan")
    print("\n== mutation testing", file=stream)  # type: ignore[arg-type]
    per_file: dict[str, Counter[str]] = defaultdict(Counter)
    for o in generated_mutants:
        per_file[o.path][o.status] += 1
    for path in sorted(per_file):
        c = per_file[path]
        n = c["killed"] + c["timeout"] + c["survived"]
        skipped = f"  ({c['not run']} not run)" if c["not run"] else ""
        print(f"  {path:<40} {c['killed'] + c['timeout']:>3}/{n:<3} killed{skipped}", file=stream)  # type: ignore[arg-type]
    for o in outcomes:
        if o.known is not None:
            print(f"  known: {o.known:<58} {o.status}", file=stream)  # type: ignore[arg-type]
    survivors = [o for o in outcomes if o.status == "survived"]
    print(f"\n  {len(killed)}/{len(ran)} generated mutants killed ({100 * rate:.1f} %), "  # type: ignore[arg-type]
          f"{sum(o.status == 'timeout' for o in ran)} of them by timeout; {generated} generated in all, "
          f"{len(generated_mutants) - len(ran)} sampled but not run; wall time {wall_s / 60:.1f} min", file=stream)
    if survivors:
        print(f"\n== {len(survivors)} survivors", file=stream)  # type: ignore[arg-type]
        for o in survivors:
            print(f"\n{o.key}{'  (KNOWN: ' + o.known + ')' if o.known else ''}\n{o.diff}", file=stream)
    return {"killed": len(killed), "ran": len(ran), "kill_rate": rate, "generated": generated, "wall_s": wall_s,
            "outcomes": [asdict(o) for o in outcomes]}


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python scripts/mutants.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("--seed", type=int, default=0, help="seed of the sample (default 0)")
    parser.add_argument("--max-mutants", type=int, default=80,
                        help="generated mutants to run (stratified sample; default 80: about 15 min on 2 cores)")
    parser.add_argument("--jobs", type=int, default=2, help="copies of the repository run side by side (default 2)")
    parser.add_argument("--budget-min", type=float, default=15.0,
                        help="start no mutant after this many minutes (default 15)")
    parser.add_argument("--only", default=None, help="only targets whose path contains this text")
    parser.add_argument("--list", action="store_true", help="print the sampled mutants and exit (runs nothing)")
    parser.add_argument("--json", type=Path, default=None, help="write the outcomes to this JSON file")
    parser.add_argument("--survivors-of", type=Path, default=None, metavar="JSON",
                        help="run only the survivors recorded in an earlier --json file (after adding tests)")
    args = parser.parse_args(argv)

    mutants, warnings = all_mutants()
    for warning in warnings:
        print(f"warning: {warning}", file=sys.stderr)
    if args.only:
        mutants = [m for m in mutants if args.only in m.path]
    chosen = sample(mutants, args.max_mutants, args.seed)
    if args.survivors_of:
        earlier = json.loads(args.survivors_of.read_text())["outcomes"]
        wanted = {(o["key"], o["diff"]) for o in earlier if o["status"] == "survived" and o["known"] is None}
        chosen = [m for m in mutants if (m.key, m.diff) in wanted]
    try:
        known = [known_mutant(case) for case in KNOWN if not args.only or args.only in case.path]
        known = [] if args.survivors_of else known
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    queue = known + chosen
    what = (f"the {len(chosen)} survivors of {args.survivors_of}" if args.survivors_of
            else f"{len(chosen)} sampled (seed {args.seed})")
    print(f"{len(mutants)} mutants generated in {len(TARGETS)} files; running {what} + {len(known)} known, "
          f"{args.jobs} at a time", flush=True)
    if args.list:
        for mutant in queue:
            print(f"\n{mutant.key}\n{mutant.diff}")
        return 0

    tick = time.perf_counter()
    deadline = tick + 60 * args.budget_min
    with tempfile.TemporaryDirectory(prefix="acfnet-mutants-") as workdir:
        runner = Runner(ROOT, args.jobs, Path(workdir))
        try:
            runner.check_baseline(sorted({m.tests for m in queue}))
        except RuntimeError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2

        def one(mutant: Mutant) -> Outcome:
            if time.perf_counter() > deadline:
                return _not_run(mutant)
            outcome = runner.run(mutant)
            print(f"  {outcome.status:<8} {outcome.seconds:5.1f} s  {outcome.key}", flush=True)
            return outcome

        with ThreadPoolExecutor(args.jobs) as pool:
            outcomes = list(pool.map(one, queue))
    summary = report(outcomes, len(mutants), time.perf_counter() - tick)
    summary.update(seed=args.seed, max_mutants=args.max_mutants, jobs=args.jobs)
    if args.json:
        args.json.write_text(json.dumps(summary, indent=1, ensure_ascii=False))
    return 0


if __name__ == "__main__":
    sys.exit(main())
