"""The one schema layer of experiment configs and sweep files: pydantic v2 builds typed sections from plain YAML
data, and its ``ValidationError`` becomes our :class:`acfnet.errors.ConfigError` here, in one place.

A *section* is a stdlib dataclass whose field types hold the bounds and choices (``Annotated[int, Ge(1)]``,
``Literal[...]``). :func:`convert` builds one from plain data and runs its ``validate(prefix)``; :func:`translate`
turns the first pydantic error into ONE ``ConfigError`` (dotted key, source, what was expected, "did you mean");
:func:`check_fields` applies the field types to a section built in code. Why pydantic, and the rules with
examples: docs/configs.md, "The schema layer". pydantic is imported when the first schema is built.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import inspect
import re
import types
import typing
from collections.abc import Iterable, Mapping
from typing import Annotated, Any

from annotated_types import Ge

from acfnet.errors import ConfigError

__all__ = ["NonNegativeInt", "PositiveInt", "Sources", "check_fields", "convert", "error_message", "join_key",
           "one_of", "run_validate", "suggest", "to_dict", "translate"]

#: Field types of counts and sizes (``expected an integer >= 1, got 0``).
PositiveInt = Annotated[int, Ge(1)]
NonNegativeInt = Annotated[int, Ge(0)]


def suggest(word: str, candidates: Iterable[str]) -> str:
    """`` (did you mean 'batch_size'?)`` for the closest of ``candidates``, or ``""``."""
    close = difflib.get_close_matches(word, list(candidates), n=1, cutoff=0.5)
    return f" (did you mean {close[0]!r}?)" if close else ""


def one_of(value: Any, choices: Iterable[Any]) -> str:
    """``must be one of 'a', 'b', got 'c' (did you mean ...?)``: the message of a value outside ``choices``."""
    choices = list(choices)
    hint = suggest(str(value), [str(c) for c in choices])
    return f"must be one of {', '.join(map(repr, choices))}, got {value!r}{hint}"


def error_message(exc: ConfigError) -> str:
    """The bare message of a ConfigError (its str() is ``key (in source): message``), to re-raise it with
    another key or source."""
    text = str(exc)
    prefix = f"{exc.key} (in {exc.source}): " if exc.source else f"{exc.key}: "
    return text[len(prefix):] if text.startswith(prefix) else text


_INDEX_RE = re.compile(r"\[\d+\]")
_NUMBER_RE = re.compile(r"^\s*[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?\s*$")
_INTEGER_RE = re.compile(r"^\s*[+-]?\d+\s*$")


class Sources:
    """Where each dotted key's value came from (a file path or a command-line override); the closest
    recorded parent key answers for keys below it, ``default`` for the rest."""

    def __init__(self, default: str | None) -> None:
        self.default = default
        self.by_key: dict[str, str] = {}

    def record_tree(self, tree: Mapping[str, Any], source: str, prefix: str = "") -> None:
        for key, value in tree.items():
            dotted = f"{prefix}{key}"
            self.by_key[dotted] = source
            if isinstance(value, Mapping):
                self.record_tree(value, source, f"{dotted}.")

    def of(self, key: str) -> str | None:
        parts = _INDEX_RE.sub("", key).split(".")  # an item (data.crop[1]) comes from where its list came from
        keys = (".".join(parts[:end]) for end in range(len(parts), 0, -1))  # the key, then its parents
        return next((self.by_key[k] for k in keys if k in self.by_key), self.default)


# ---------------------------------------------------------------------------------------------- building


def _number_input(value: Any) -> Any:
    """A boolean is no number; a number written as text (YAML reads ``1e-3`` and ``1e2`` as strings) is one."""
    if isinstance(value, bool):
        raise ValueError("_bool_")  # translated by translate() into "expected a number"
    if isinstance(value, str) and _NUMBER_RE.match(value):
        return int(value) if _INTEGER_RE.match(value) else float(value)
    return value


def _bool_to_text(value: Any) -> Any:
    return ("true" if value else "false") if isinstance(value, bool) else value


def _project_rules(node: Any) -> Any:
    """The pydantic core schema ``node`` with the project's conversion rules applied to every part of it."""
    from pydantic_core import core_schema

    if isinstance(node, list):
        return [_project_rules(item) for item in node]
    if not isinstance(node, dict):
        return node
    out = {key: _project_rules(value) for key, value in node.items()}
    kind = out.get("type")
    if kind == "bool":
        out["strict"] = True
    elif kind == "str":
        out["coerce_numbers_to_str"] = True
    elif kind == "dataclass-args":
        out["extra_behavior"] = "forbid"
    elif kind == "dict" and out.get("values_schema", {}).get("type") == "str":  # tags: {x: true} → "true"
        out["values_schema"] = core_schema.no_info_before_validator_function(_bool_to_text, out["values_schema"])
    if kind in ("int", "float"):
        return core_schema.no_info_before_validator_function(_number_input, out)
    return out


@functools.cache
def _validator(tp: Any) -> Any:
    from pydantic import TypeAdapter
    from pydantic_core import SchemaValidator

    adapter = TypeAdapter(tp)
    return SchemaValidator(_project_rules(adapter.core_schema))


def convert(tp: Any, data: Any, *, prefix: str = "", sources: Sources | None = None,
            error_class: type[ConfigError] = ConfigError, validate: bool = True) -> Any:
    """``data`` (plain YAML data) as an instance of ``tp``, checked; raises ONE ``error_class``.

    ``prefix`` is the dotted key of ``data`` (``""`` for a whole file, ``"resources"`` for a sweep's
    resources); ``sources`` says where each key came from. With ``validate`` the result's ``validate(prefix)``
    runs too (:func:`run_validate`).
    """
    from pydantic import ValidationError

    sources = sources or Sources(None)
    try:
        obj = _validator(tp).validate_python(data)
    except ValidationError as exc:
        raise translate(exc, tp, prefix=prefix, sources=sources, error_class=error_class) from None
    if validate:
        run_validate(obj, prefix, sources, error_class)
    return obj


def run_validate(obj: Any, prefix: str, sources: Sources, error_class: type[ConfigError] = ConfigError) -> None:
    """Run the value rules of ``obj``: its ``validate(prefix)`` (or, without one, those of its dataclass
    fields); a ConfigError keeps its key and gets the source that key came from. An empty ``prefix`` (a
    whole document) leaves the section's own default prefix (``ModelConfig.validate`` says ``model.…``)."""
    validate = getattr(obj, "validate", None)
    if not callable(validate):
        for fld in dataclasses.fields(obj) if dataclasses.is_dataclass(obj) else ():
            run_validate(getattr(obj, fld.name), join_key(prefix, fld.name), sources, error_class)
        return
    key = prefix or type(obj).__name__
    try:
        if prefix and "prefix" in inspect.signature(validate).parameters:
            validate(prefix=prefix)
        else:
            validate()
    except ConfigError as exc:
        raise error_class(exc.key, error_message(exc), exc.source or sources.of(exc.key)) from None
    except (ValueError, TypeError) as exc:
        raise error_class(key, str(exc), sources.of(key)) from None
    except ArithmeticError as exc:  # e.g. a rule's formula dividing by a huge value that rounds to 0
        raise error_class(key, f"a value is far out of range ({type(exc).__name__}: {exc} in its validation); use "
                          "values of ordinary size", sources.of(key)) from None


def check_fields(section: Any, prefix: str) -> None:
    """Check the field values of the dataclass ``section`` as built in code (``TrainConfig(batch_size=0)``)
    against its field types, with :func:`convert`'s rules; raises ONE ConfigError naming ``prefix.field``.

    A value the conversion would change is refused too (``"3"`` or ``3.0`` for an integer, a mapping for a
    section; an integer for a float is fine): code gets the types it declares, numbers-as-text are for YAML."""
    checked = convert(type(section), to_dict(section), prefix=prefix, validate=False)
    change = _first_change(section, checked, ())
    if change is not None:
        loc, value = change
        key, field_tp, _ = _walk(type(section), loc)
        raise ConfigError(join_key(prefix, key), f"expected {_kind(field_tp)}, got {_got(value)}")


def _first_change(given: Any, checked: Any, loc: tuple[Any, ...]) -> tuple[tuple[Any, ...], Any] | None:
    """(location, value) of the first value in ``given`` that its conversion ``checked`` differs from, or None."""
    if dataclasses.is_dataclass(checked) and type(given) is type(checked):
        pairs = [(f.name, getattr(given, f.name), getattr(checked, f.name)) for f in dataclasses.fields(checked)]
    elif isinstance(given, Mapping) and isinstance(checked, Mapping) and given.keys() == checked.keys():
        pairs = [(key, given[key], checked[key]) for key in given]
    elif isinstance(given, (list, tuple)) and isinstance(checked, (list, tuple)) and len(given) == len(checked):
        pairs = list(zip(range(len(given)), given, checked, strict=True))
    else:
        same_type = type(given) is type(checked) or isinstance(checked, float)  # an int for a float is one
        same = (given == checked and same_type) or (_is_nan(given) and _is_nan(checked))
        return None if same else (loc, given)
    for part, given_value, checked_value in pairs:
        found = _first_change(given_value, checked_value, (*loc, part))
        if found is not None:
            return found
    return None


def _is_nan(value: Any) -> bool:
    return isinstance(value, float) and value != value


def to_dict(section: Any) -> Any:
    """A section as nested plain data (dicts, lists for tuples, str for paths): JSON / YAML serialisable, and
    what :func:`convert` reads back into an equal section."""
    if dataclasses.is_dataclass(section) and not isinstance(section, type):
        return {f.name: to_dict(getattr(section, f.name)) for f in dataclasses.fields(section)}
    if isinstance(section, Mapping):
        return {str(k): to_dict(v) for k, v in section.items()}
    if isinstance(section, (list, tuple)):
        return [to_dict(v) for v in section]
    if section is None or isinstance(section, (bool, int, float, str)):
        return section
    return str(section)


# ---------------------------------------------------------------------------------------------- translating


def join_key(prefix: str, name: str) -> str:
    """``prefix`` + ``name`` as a dotted key (``grid.loss.sigma`` + ``[1]`` → ``grid.loss.sigma[1]``)."""
    if not prefix or not name:
        return prefix or name
    return f"{prefix}{name}" if name.startswith("[") else f"{prefix}.{name}"


def _unwrap(tp: Any) -> Any:
    """``Annotated[X, ...]`` → ``X``; ``X | None`` → ``X``."""
    if typing.get_origin(tp) is typing.Annotated:
        return _unwrap(typing.get_args(tp)[0])
    options = [a for a in typing.get_args(tp) if a is not type(None)]
    if typing.get_origin(tp) in (typing.Union, types.UnionType) and len(options) == 1:
        return _unwrap(options[0])
    return tp


def _fields(tp: Any) -> dict[str, Any]:
    """Field name → (type, the fix to say when it is missing: ``field(metadata={"doc": ...})``) of a dataclass."""
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        hints = typing.get_type_hints(tp, include_extras=True)
        return {f.name: (hints[f.name], f.metadata.get("doc")) for f in dataclasses.fields(tp) if f.init}
    return {}


def _walk(tp: Any, loc: tuple[Any, ...]) -> tuple[str, Any, str | None]:
    """Follow pydantic's error location ``loc`` through ``tp``: (dotted key, type there, field description).

    pydantic names the branch of a union it tried in ``loc`` (``'list[int]'``); those labels are skipped."""
    key, description, key_tp = "", None, Any
    for part in loc:
        bare = _unwrap(tp)
        origin, args = typing.get_origin(bare), typing.get_args(bare)
        if origin in (typing.Union, types.UnionType):
            continue  # a union's branch label
        if part == "[key]":  # pydantic's mark of a mapping's key: the key itself is wrong (it is already named)
            tp = key_tp
            continue
        fields = _fields(bare)
        if fields and isinstance(part, str):
            tp, description = fields.get(part, (Any, None))
            key = join_key(key, part)
        elif origin in (dict, Mapping) or bare is dict:
            key_tp, tp = args if len(args) == 2 else (Any, Any)
            key = join_key(key, str(part))
        elif isinstance(part, int):
            if origin is tuple and args and args[-1] is not Ellipsis:
                tp = args[part] if part < len(args) else Any
            else:
                tp = args[0] if args else Any
            key = join_key(key, f"[{part}]")
        else:
            tp = Any
            key = join_key(key, str(part))
    return key, tp, description


def _kind(tp: Any) -> str:
    bare = _unwrap(tp)
    names = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}
    if dataclasses.is_dataclass(bare):
        return f"a {bare.__name__}"
    return names.get(bare, "a valid value")


def _bounds(tp: Any) -> str:
    """`` >= 1`` from ``Annotated[int, Ge(1)]``-style metadata (`` > 0 and <= 1`` for two bounds, `` (or
    null)`` after those of ``X | None``): the fix to say, else ``""``."""
    nullable = ""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):  # Annotated[int, Ge(1)] | None
        options = [a for a in typing.get_args(tp) if a is not type(None)]
        nullable = " (or null)" if type(None) in typing.get_args(tp) else ""
        tp = options[0] if len(options) == 1 else tp
    metadata = typing.get_args(tp)[1:] if typing.get_origin(tp) is typing.Annotated else ()  # nested ones are flat
    signs = (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<="))
    bounds = [f"{sign} {bound:g}" if isinstance(bound, float) else f"{sign} {bound}"
              for meta in metadata for attr, sign in signs if (bound := getattr(meta, attr, None)) is not None]
    return f" {' and '.join(bounds)}{nullable}" if bounds else ""


def _got(value: Any) -> str:
    shown = repr(value)
    if len(shown) > 80:
        shown = f"{shown[:60]}…{shown[-15:]}"
    return f"{shown} ({type(value).__name__})"


def translate(exc: Any, tp: Any, *, prefix: str = "", sources: Sources | None = None,
              error_class: type[ConfigError] = ConfigError) -> ConfigError:
    """The first error of pydantic's ``ValidationError`` ``exc`` (raised validating ``tp``) as ONE ConfigError.

    The key is ``prefix`` + pydantic's location written as a dotted key; the source is where that key came
    from; the message says what was expected and, for an unknown key or choice, the closest valid one.
    """
    sources = sources or Sources(None)
    error = exc.errors(include_url=False)[0]
    loc, kind, value = tuple(error["loc"]), error["type"], error.get("input")
    ctx = error.get("ctx") or {}
    if kind in ("extra_forbidden", "unexpected_keyword_argument"):
        parent, parent_tp, _ = _walk(tp, loc[:-1])
        valid = list(_fields(_unwrap(parent_tp)))
        name = str(loc[-1])
        dotted = join_key(join_key(prefix, parent), name)
        section = join_key(prefix, parent) or "the top level"
        return error_class(dotted, f"unknown key in {section}{suggest(name, valid)}; valid keys: {', '.join(valid)}",
                           sources.of(dotted))
    inner, field_tp, description = _walk(tp, loc)
    key = join_key(prefix, inner) or "<top level>"
    where = sources.of(key)
    if kind == "missing" and loc and isinstance(loc[-1], int):  # a fixed-length list that is too short
        key, field_tp, _ = _walk(tp, loc[:-1])
        key = join_key(prefix, key)
        kind = "too_short"  # pydantic gives the whole list as the input
    if kind in ("missing", "missing_argument"):
        hint = f"; {description}" if description else ""
        return error_class(key, f"required key is missing{hint}", sources.of(key.rpartition(".")[0]) or where)
    if kind == "value_error" and isinstance(ctx.get("error"), ConfigError):
        raised = ctx["error"]
        sub = join_key(key, raised.key) if raised.key else key
        return error_class(sub, error_message(raised), raised.source or sources.of(sub))
    bare = _unwrap(field_tp)
    if kind == "literal_error":
        return error_class(key, one_of(value, typing.get_args(bare)), where)
    if kind in ("greater_than", "greater_than_equal", "less_than", "less_than_equal", "multiple_of"):
        return error_class(key, f"expected {_kind(field_tp)}{_bounds(field_tp)}, got {value!r}", where)
    if kind in ("too_long", "too_short"):
        args = typing.get_args(bare)
        if typing.get_origin(bare) is tuple and args and args[-1] is not Ellipsis:
            return error_class(key, f"expected a list of {len(args)} values, got {_got(value)}", where)
        wanted = "at most" if kind == "too_long" else "at least"
        size = ctx.get("max_length", ctx.get("min_length"))
        shape = "a non-empty list" if (kind, size) == ("too_short", 1) else f"a list of {wanted} {size} values"
        return error_class(key, f"expected {shape}, got {_got(value)}", where)
    section = f"a mapping of {getattr(bare, '__name__', 'section')} fields"
    shapes = {"dict_type": "a mapping", "dataclass_type": section, "dataclass_exact_type": section,
              **dict.fromkeys(("tuple_type", "list_type", "iterable_type", "set_type"), "a list")}
    if kind in shapes:
        return error_class(key, f"expected {shapes[kind]}, got {_got(value)}", where)
    if kind.startswith(("int_", "float_", "bool_", "string_", "finite_number")) or str(ctx.get("error")) == "_bool_":
        return error_class(key, f"expected {_kind(field_tp)}, got {_got(value)}", where)
    return error_class(key, f"{error['msg']}, got {_got(value)}", where)
