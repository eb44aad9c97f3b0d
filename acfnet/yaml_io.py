"""The one YAML reader of the project: ``yaml.SafeLoader`` that refuses duplicate keys and alias bombs.

Every YAML text acfnet and the orchestrator read goes through :func:`load_yaml`, which checks the composed node
graph (:func:`check_node_graph`: duplicate keys, size, recursion, depth) before anything is built; what it
refuses and why: docs/configs.md, "Reading YAML". Every problem is one :class:`acfnet.errors.ConfigError`; the
caller chooses the class (``error_class``, e.g. the orchestrator's ``SweepError``) and the key of whole-file
problems (``<yaml>``).
"""

from __future__ import annotations

import functools
from typing import Any

import yaml
from yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode

from acfnet.errors import ConfigError
from acfnet.schema import join_key

__all__ = ["MAX_DEPTH", "MAX_NODES", "StrictSafeLoader", "YamlLimitError", "load_yaml"]

#: Most YAML nodes (scalars, lists, mappings) a document may expand to, counting every use of an alias.
#: The largest shipped config has about 300; a sweep file a few dozen.
MAX_NODES = 100_000
#: Deepest nesting of lists / mappings in a document (the shipped files use 3).
MAX_DEPTH = 50
_MERGE_TAG = "tag:yaml.org,2002:merge"


class YamlLimitError(yaml.YAMLError):
    """A document broke one of the loader's rules (duplicate key, size, depth, recursion)."""

    def __init__(self, key: str, problem: str) -> None:
        self.key = key
        self.problem = problem
        super().__init__(problem)


def _line(node: Node) -> int:
    return node.start_mark.line + 1


def _dotted(path: tuple[str, ...]) -> str:
    text = functools.reduce(join_key, path, "") or "<top level>"
    return text if len(text) <= 120 else f"{text[:60]}…{text[-55:]}"


def check_node_graph(root: Node, *, max_nodes: int = MAX_NODES, max_depth: int = MAX_DEPTH) -> int:
    """The expanded node count of ``root``; raises :class:`YamlLimitError` for a duplicate key, a recursive
    alias, nesting deeper than ``max_depth`` or more than ``max_nodes`` expanded nodes.

    ``size(node) = 1 + Σ size(child)``, memoised per node object (an alias is the same object as its anchor),
    so each distinct node is visited once; the recursion is at most ``max_depth`` deep.
    """
    sizes: dict[int, int] = {}
    active: set[int] = set()  # the nodes on the path from the root: meeting one again is a recursive alias

    def size(node: Node, path: tuple[str, ...], depth: int) -> int:
        ident = id(node)
        if ident in sizes:
            return sizes[ident]
        if ident in active:
            raise YamlLimitError(_dotted(path), f"recursive alias at line {_line(node)} (a node that contains "
                                 "itself); write the values out")
        if depth > max_depth:
            raise YamlLimitError(_dotted(path), f"nested deeper than {max_depth} levels at line {_line(node)}")
        active.add(ident)
        total = 1 + sum(size(child, child_path, depth + 1) for child, child_path in _children(node, path))
        active.discard(ident)
        if total > max_nodes:
            raise YamlLimitError(
                _dotted(path),
                f"expands to more than {max_nodes:,} values (the aliases at line {_line(node)} and below "
                "repeat the same data over and over); write the values out",
            )
        sizes[ident] = total
        return total

    return size(root, (), 0)


def _children(node: Node, path: tuple[str, ...]) -> list[tuple[Node, tuple[str, ...]]]:
    """The child nodes of a collection with their paths; checks a mapping's keys for duplicates."""
    if isinstance(node, SequenceNode):
        return [(child, (*path, f"[{i}]")) for i, child in enumerate(node.value)]
    if not isinstance(node, MappingNode):
        return []
    children: list[tuple[Node, tuple[str, ...]]] = []
    seen: dict[tuple[str, str], Node] = {}
    for key_node, value_node in node.value:
        if key_node.tag == _MERGE_TAG:
            children.append((value_node, path))
            continue
        if isinstance(key_node, ScalarNode):
            name, token = key_node.value, (key_node.tag, key_node.value)
            if token in seen:
                raise YamlLimitError(
                    _dotted((*path, name)),
                    f"duplicate key {name!r} at line {_line(key_node)} (first at line {_line(seen[token])}); "
                    "YAML would silently keep the last one: remove one of them",
                )
            seen[token] = key_node
        else:  # a list or mapping as a key: its nodes count too
            name = f"<{type(key_node).__name__}>"
            children.append((key_node, (*path, name)))
        children.append((value_node, (*path, name)))
    return children


class StrictSafeLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that checks each composed document with :func:`check_node_graph` before building it."""

    def compose_document(self) -> Node:
        node = super().compose_document()
        check_node_graph(node)
        return node

    def construct_object(self, node: Node, deep: bool = False) -> Any:
        """PyYAML's constructors fail with AttributeError / KeyError / IndexError on some explicitly tagged
        values (``!!timestamp abc``, ``!!bool abc``, ``!!int ''``): report those as YAML errors at the node."""
        try:
            return super().construct_object(node, deep=deep)
        except (AttributeError, IndexError, KeyError, TypeError, ValueError) as exc:
            shown = repr(node.value)[:60] if isinstance(node, ScalarNode) else f"a {node.id}"
            reason = " ".join(str(exc).split(";")[0].split())[:120]
            raise yaml.constructor.ConstructorError(
                None, None, f"cannot build the value {shown} as {node.tag} ({type(exc).__name__}: {reason})",
                node.start_mark,
            ) from None


def load_yaml(
    text: str,
    source: str | None,
    *,
    key: str = "<yaml>",
    error_class: type[ConfigError] = ConfigError,
) -> Any:
    """Parse one YAML document with :class:`StrictSafeLoader`; raise ``error_class(key, message, source)``.

    ``source`` names where ``text`` came from (a file path, "command line"); ``key`` is the dotted key the
    text belongs to (``<yaml>`` or another ``<...>`` for a whole file, ``train.lr`` for an override value).
    A duplicate key or an alias bomb is reported with its own dotted key (under ``key`` for an override).
    """
    try:
        return yaml.load(text, Loader=StrictSafeLoader)  # a SafeLoader subclass: plain data only
    except YamlLimitError as exc:
        whole_file = key.startswith("<")  # "<yaml>", "<file>": the text is a whole file
        inner = exc.key if whole_file else (key if exc.key == "<top level>" else f"{key}.{exc.key}")
        raise error_class(inner, exc.problem, source) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        context = getattr(exc, "context", None)
        detail = f"{problem} ({context})" if context and "constructor" in type(exc).__module__ else problem
        raise error_class(key, f"invalid YAML{where}: {detail}", source) from None
    except RecursionError:
        raise error_class(key, "invalid YAML: nested too deeply to read", source) from None
    except ValueError as exc:  # e.g. an integer literal of more than 4300 digits (Python's int limit)
        reason = " ".join(str(exc).split(";")[0].split())[:200]
        raise error_class(key, f"invalid YAML: a value Python cannot build ({reason}); write it shorter",
                          source) from None
