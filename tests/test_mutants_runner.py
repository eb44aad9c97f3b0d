"""The mutation runner's generation and sampling (``scripts/mutants.py``), on small sources: no test run."""

from __future__ import annotations

import ast
import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load_runner():
    spec = importlib.util.spec_from_file_location("acfnet_mutants_runner", ROOT / "scripts" / "mutants.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


mutants = _load_runner()

SOURCE = '''
def target(a, b, flags: list[int] | None = None, scale=2):
    """Docstring with a < b and 1 + 2: never mutated."""
    if a < b and not flags:
        record(a)
        return -a * 3
    label = f"{a + 1}"
    return a + b


def untouched(a, b):
    return a < b


class Box:
    def method(self, x):
        return x == 0
'''


def _changed_line(before: str, after: str) -> list[tuple[str, str]]:
    return [(x, y) for x, y in zip(before.splitlines(), after.splitlines()) if x != y]


def test_each_operator_yields_the_expected_edit() -> None:
    found = mutants.generate("m.py", SOURCE, ["target", "Box.method"])
    edits = sorted((m.function, m.operator, _changed_line(SOURCE, m.source)[0][1].strip()) for m in found)
    expected = sorted([
        ("target", "compare", "if (a <= b) and not flags:"),
        ("target", "boolop", "if (a < b or not flags):"),
        ("target", "unary", "if a < b and (flags):"),
        ("target", "call", "pass"),
        ("target", "unary", "return (a) * 3"),
        ("target", "binop", "return (-a / 3)"),
        ("target", "constant", "return -a * (4)"),
        ("target", "return", "return None"),  # return -a * 3
        ("target", "binop", "return (a - b)"),
        ("target", "return", "return None"),  # return a + b
        ("Box.method", "compare", "return (x != 0)"),
        ("Box.method", "constant", "return x == (1)"),
        ("Box.method", "return", "return None"),
    ])
    assert edits == expected  # one mutant per edit, nothing else (no docstring, f-string, annotation, default)


def test_docstrings_strings_annotations_defaults_and_unlisted_functions_are_left_alone() -> None:
    for mutant in mutants.generate("m.py", SOURCE, ["target", "Box.method"]):
        (before, after), = _changed_line(SOURCE, mutant.source)  # exactly one line changes
        assert "Docstring" not in before and 'f"' not in before and "def " not in before
        assert ast.parse(mutant.source)  # valid Python
        assert "untouched" not in mutant.function
        assert mutant.diff == f"@@ -{mutant.line} +{mutant.line} @@\n-{before}\n+{after}"


def test_an_edit_keeps_precedence() -> None:
    """A mutant that changes ``+`` to ``-`` inside ``a * (b + c)`` keeps the parentheses' meaning."""
    source = "def f(a, b, c):\n    return a * (b + c) - c\n"
    found = mutants.generate("m.py", source, ["f"])
    by_text = {m.source.splitlines()[1].strip(): m for m in found}
    assert "return a * ((b - c)) - c" in by_text
    assert "return (a * (b + c) + c)" in by_text
    namespace: dict = {}
    exec(compile(by_text["return a * ((b - c)) - c"].source, "m.py", "exec"), namespace)
    assert namespace["f"](2, 5, 1) == 2 * (5 - 1) - 1


def test_sampling_is_deterministic_stratified_and_seeded() -> None:
    pool = [mutants.Mutant(path=f"f{i % 3}.py", function="x", line=i, operator="binop", diff=str(i), source="")
            for i in range(90)]
    first = [m.key for m in mutants.sample(pool, 15, seed=0)]
    assert first == [m.key for m in mutants.sample(pool, 15, seed=0)]
    assert first != [m.key for m in mutants.sample(pool, 15, seed=1)]
    assert sorted(m.path for m in mutants.sample(pool, 15, seed=0)) == ["f0.py"] * 5 + ["f1.py"] * 5 + ["f2.py"] * 5
    assert len(mutants.sample(pool, 500, seed=0)) == 90


def test_every_listed_function_exists_and_every_known_case_applies() -> None:
    """TARGETS and KNOWN stay in step with the code (a renamed function or an edited line shows up here)."""
    for target in mutants.TARGETS:
        source = (ROOT / target.path).read_text(encoding="utf-8")
        assert mutants.missing_functions(source, target.functions) == [], target.path
        assert all((ROOT / t).is_file() for t in target.tests), target.tests
    for case in mutants.KNOWN:
        mutant = mutants.known_mutant(case, ROOT)
        assert mutant.source != (ROOT / case.path).read_text(encoding="utf-8")


def test_a_known_case_that_no_longer_applies_is_an_error(tmp_path: Path) -> None:
    (tmp_path / "m.py").write_text("x = 1\n")
    case = mutants.Known("gone", "m.py", "x = 2", "x = 3", ())
    with pytest.raises(ValueError, match="occurs 0 times"):
        mutants.known_mutant(case, tmp_path)
