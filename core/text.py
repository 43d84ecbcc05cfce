"""Plain-text output shared by the commands and the benchmarks."""

from __future__ import annotations


def table(rows: list[list[str]]) -> str:
    """``rows`` (the first one the header) as left-aligned columns two spaces apart, with a
    dashed line under the header."""
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)
