"""Markdown tables, one writer for every report: ``metrics.md``, the benchmark modules' output, a sweep's and an
evaluation's summaries."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

__all__ = ["markdown_cell", "markdown_table"]


def markdown_cell(value: Any) -> str:
    """``str(value)`` safe inside a table cell: ``|`` escaped, line breaks turned into spaces."""
    return str(value).replace("|", "\\|").replace("\n", " ")


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A Markdown table (header, separator, one line per row) of :func:`markdown_cell` cells."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(markdown_cell(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)
