"""Plain-text output shared by the commands and the benchmarks."""

from __future__ import annotations


def table(rows: list[list[str]]) -> str:
    """``rows`` (the first one the header) as left-aligned columns two spaces apart, with a
    dashed line under the header."""
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def number(v, digits: int = 3) -> str:
    """``v`` with ``digits`` decimals; ``-`` for None or NaN (no value: no segment, no scale)."""
    return "-" if v is None or v != v else f"{v:.{digits}f}"


def t_rel_words(t_rel, t_rel_scale_aligned, scale_fit, digits: int = 2) -> str:
    """``t_rel 9.10 % (scale-aligned 2.30 %, scale fit x1.250)``: the metric-scale number with
    the scale view beside it (``core.metrics``), one phrase for every command's line."""
    return (
        f"t_rel {number(t_rel, digits)} % (scale-aligned {number(t_rel_scale_aligned, digits)} %,"
        f" scale fit x{number(scale_fit, 3)})"
    )
