"""The per-pair error table: model and baselines side by side, pair by pair or summarised.

For sequences too short for the KITTI segment metric (no 100 m segment, so no t_rel): each
trajectory's :class:`core.metrics.PairErrors` (translation error m, rotation error deg, scale
ratio ``|t_est| / |t_gt|``) in one table, with the baselines beside the model so a number
means something. Up to ``max_rows`` pairs are listed, a line per trajectory under each pair; a
summary (median, mean, max over the pairs with an estimate) always follows. ``scale est/gt``
is the ratio of step lengths: 1 the right scale, 0.5 steps half as long as the true ones.
"""

from __future__ import annotations

import warnings

import numpy as np

from core import text
from core.metrics import PairErrors

MAX_ROWS = 20
"""Sequences with at most this many pairs are listed pair by pair."""

STATS = ("median", "mean", "max")
_STAT = {"median": np.nanmedian, "mean": np.nanmean, "max": np.nanmax}
_FIELDS = (("t_err", "t_m"), ("r_err", "r_deg"), ("scale_ratio", "scale_ratio"))


def _stat(kind: str, v: np.ndarray) -> float:
    with warnings.catch_warnings():  # all NaN (no estimated pair): NaN, said as "-"
        warnings.simplefilter("ignore", RuntimeWarning)
        return float(_STAT[kind](v)) if len(v) else float("nan")


def _cell(v: float, digits: int) -> str:
    return "-" if v != v else f"{v:.{digits}f}"


def pair_summary(errors: dict[str, PairErrors], max_rows: int = MAX_ROWS, first: int = 0) -> dict:
    """JSON-ready: per trajectory {stat: {t_m, r_deg, scale_ratio}}, and the per-pair rows
    (``pairs``) when there are at most ``max_rows`` pairs. ``first``: the frame number of the
    errors' first frame (a window of a longer sequence), so pairs are named by their frames."""
    out: dict = {"trajectories": {}}
    for name, e in errors.items():
        out["trajectories"][name] = {
            s: {key: _stat(s, getattr(e, f)) for f, key in _FIELDS} for s in STATS
        }
    ref = next(iter(errors.values()), None)
    if ref is not None and len(ref) <= max_rows:
        out["pairs"] = [
            {"pair": [first + i, first + i + 1], "gt_step_m": float(ref.step[i]),
             **{name: {key: float(getattr(e, f)[i]) for f, key in _FIELDS}
                for name, e in errors.items()}}
            for i in range(len(ref))
        ]  # fmt: skip
    return out


def pair_table(errors: dict[str, PairErrors], max_rows: int = MAX_ROWS, first: int = 0) -> str:
    """The table as text (``core.text.table``): per-pair rows for up to ``max_rows`` pairs,
    then the summary rows. ``errors``: trajectory name -> its pair errors, model first;
    ``first``: the frame number of their first frame."""
    ref = next(iter(errors.values()))
    parts = []
    if len(ref) <= max_rows:
        # One line per trajectory under each pair (not one column group per trajectory): the
        # table stays as narrow as the summary, whose columns it shares.
        rows = [["pair", "gt step m", "trajectory", "t err m", "r err deg", "scale est/gt"]]
        for i in range(len(ref)):
            for k, (name, e) in enumerate(errors.items()):
                pair = f"{first + i}-{first + i + 1}"
                lead = [pair, _cell(ref.step[i], 3)] if k == 0 else ["", ""]
                rows.append(lead + [name] + [_cell(getattr(e, f)[i], 3) for f, _ in _FIELDS])
        parts.append(text.table(rows))
    rows = [["trajectory", "over pairs", "t err m", "r err deg", "scale est/gt"]]
    for name, e in errors.items():
        for s in STATS:
            rows.append([name, s] + [_cell(_stat(s, getattr(e, f)), 3) for f, _ in _FIELDS])
    parts.append(text.table(rows))
    return "\n\n".join(parts)
