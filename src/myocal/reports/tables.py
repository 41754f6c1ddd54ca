"""One table type for every report: built once from its cells, rendered as Markdown (``report.md``)
and as HTML (the summary of ``report.html``), with the number formatting both use.

Numbers in result files go through :func:`json_number` (a non-finite value is ``null``, which JSON
can hold), numbers in tables through :func:`fmt` (a missing or non-finite one is ``-``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


def json_number(v) -> float | None:
    """``v`` as a JSON number: None for a missing or non-finite value (JSON has no NaN or infinity)."""
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def fmt(v, spec: str = ".3g") -> str:
    """A number for a table cell: ``-`` for a missing or non-finite one; text is shown as it is."""
    if v is None or isinstance(v, bool):
        return "-" if v is None else str(v)
    try:
        x = float(v)
    except (TypeError, ValueError):
        return str(v)
    return format(x, spec) if math.isfinite(x) else "-"


def cell(text) -> str:
    """``text`` as one Markdown table cell: a ``|`` would split it and a line break would end the row
    (cells may hold ids and file names from users' data)."""
    return str(text).replace("\\", "\\\\").replace("|", "\\|").replace("\n", " ").replace("\r", " ")


@dataclass
class Table:
    """A table: ``header`` and ``rows`` of formatted cells (see :func:`fmt`), a caption and a note."""

    caption: str
    header: list[str]
    rows: list[list[str]]
    note: str = ""

    def markdown(self, caption: bool = False) -> list[str]:
        """The table as Markdown lines (the caption as a bold line above it with ``caption``, the note
        below it); the HTML summary renders the same object (:mod:`myocal.reports.html`)."""
        lines = [f"**{self.caption}**", ""] if caption and self.caption else []
        lines += ["| " + " | ".join(cell(h) for h in self.header) + " |",
                  "|" + "---|" * len(self.header)]
        lines += ["| " + " | ".join(cell(c) for c in row) + " |" for row in self.rows]
        if self.note:
            lines += ["", self.note]
        return lines


__all__ = ["Table", "cell", "fmt", "json_number"]
