"""Markdown tables of result rows, as benchmarks and batch summaries print them."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = ["markdown_table"]


def _cell(value) -> str:
    if isinstance(value, float | np.floating):
        if not math.isfinite(value):
            return "—"
        return f"{value:.3g}" if abs(value) < 1000 else f"{value:.0f}"
    return str(value)


def markdown_table(rows: Sequence[dict], columns: Sequence[str] | None = None) -> str:
    """Rows of dicts → a GitHub markdown table (columns in first-seen order)."""
    if not rows:
        return "(no rows)"
    if columns is None:
        columns = list(dict.fromkeys(k for row in rows for k in row))
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for row in rows:
        lines.append("| " + " | ".join(_cell(row.get(c, "")) for c in columns) + " |")
    return "\n".join(lines)
