"""``evaluate poses``: score estimated trajectories against ground truth with the KITTI metric.

GT and EST are files or folders. Files: KITTI pose files (12 numbers per row, or 13 with a
leading frame index for trajectories that skip frames) or TUM files (``timestamp tx ty tz qx qy
qz qw``; ``.tum`` suffix or 8 columns); a TUM estimate is matched to TUM ground truth by
timestamp (nearest within 10 ms). Folders: every ``NN.txt`` (or ``*.tum``) of EST whose name is
also in GT is a sequence.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core import metric_registry, metrics, text
from core.errors import PoseFileError
from core.trajectory_io import read_kitti_poses_indexed, read_tum

TUM_MATCH_S = 0.01


@dataclass
class SequenceScore:
    """The KITTI metric of one estimated trajectory: from a pose file (``evaluate poses``:
    ``estimated`` frames of ``frames``) or predicted by a checkpoint (``evaluate checkpoint``,
    the eval service: ``path`` of the trajectory written). ``result`` None: the sequence has no
    ground truth to score against."""

    sequence: str
    result: metrics.KittiResult | None
    frames: int
    estimated: int | None = None
    path: str | None = None
    split: str | None = None
    """Of a checkpoint's scores: ``"validation"`` or ``"generalisation"`` (the run's
    ``data.generalisation_sequences``: a world family never trained on; never selects)."""

    def as_dict(self) -> dict:
        out = {"sequence": self.sequence, "frames": self.frames}
        if self.split is not None:
            out["split"] = self.split
        if self.estimated is not None:
            out["estimated_frames"] = self.estimated
        if self.path is not None:
            out["trajectory"] = self.path
        return {**out, **(self.result.as_dict() if self.result else {})}


def _is_tum(path: Path) -> bool:
    if path.suffix == ".tum":
        return True
    try:
        with open(path, encoding="utf-8") as f:
            for line in f:
                if line.strip() and not line.startswith("#"):
                    return len(line.split()) == 8
    except UnicodeDecodeError as exc:
        raise PoseFileError(
            f"{path}: not a text pose file (byte {exc.start} is not UTF-8); expected a KITTI or "
            "TUM trajectory"
        ) from None
    return False


def load_pair(gt_path: Path, est_path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(gt (N, 4, 4), est (N, 4, 4) with NaN rows for frames the estimate lacks)."""
    if _is_tum(gt_path) != _is_tum(est_path):
        raise PoseFileError(
            f"{gt_path} and {est_path}: one is a TUM file and the other a KITTI file; give both "
            "in the same format"
        )
    if _is_tum(gt_path):
        tg, G = read_tum(gt_path)
        te, P = read_tum(est_path)
        est = np.full_like(G, np.nan)
        if len(te) == 0:
            return G, est
        # the nearer of the two estimate stamps around each ground-truth stamp
        j = np.searchsorted(te, tg)
        cand = np.stack([np.clip(j - 1, 0, len(te) - 1), np.clip(j, 0, len(te) - 1)])
        near = cand[np.argmin(np.abs(te[cand] - tg), axis=0), np.arange(len(tg))]
        ok = np.abs(te[near] - tg) <= TUM_MATCH_S
        est[ok] = P[near[ok]]
        return G, est
    gi, G = read_kitti_poses_indexed(gt_path)
    if not np.array_equal(gi, np.arange(len(G))):
        raise PoseFileError(f"{gt_path}: ground truth must have one pose per frame, in order")
    ei, P = read_kitti_poses_indexed(est_path)
    if len(ei) and ei[-1] >= len(G):
        raise PoseFileError(
            f"{est_path}: frame {ei[-1]} is past the ground truth's last frame {len(G) - 1} "
            f"({gt_path}); are these the same sequence?"
        )
    est = np.full_like(G, np.nan)
    est[ei] = P
    return G, est


def pairs(gt: Path, est: Path) -> list[tuple[str, Path, Path]]:
    """(sequence, gt file, est file) for files or folders."""
    if gt.is_file() and est.is_file():
        return [(est.stem, gt, est)]
    if gt.is_dir() and est.is_dir():
        found = []
        for e in sorted([*est.glob("*.txt"), *est.glob("*.tum")]):
            g = gt / e.name
            if g.is_file():
                found.append((e.stem, g, e))
        if not found:
            raise PoseFileError(f"{est}: no pose file whose name is also in {gt}")
        return found
    raise PoseFileError(f"--gt {gt} and --est {est} must both be files or both be folders")


def evaluate_poses(gt: str | Path, est: str | Path, align: str = "none") -> list[SequenceScore]:
    """Score every sequence of EST against GT (see the module docstring)."""
    out = []
    for name, g, e in pairs(Path(gt), Path(est)):
        G, P = load_pair(g, e)
        r = metrics.kitti_metrics(G, P, align)
        out.append(SequenceScore(name, r, len(G), int(np.isfinite(P).all(axis=(1, 2)).sum())))
    return out


def table(scores: list[SequenceScore]) -> str:
    """The scores as a text table; an estimate that lacks frames says so under it (segments
    that touch a missing frame are not scored, so its t_rel covers the rest only). A column per
    registered metric (``core.metric_registry``, at its ``precise_digits``); the last ones are
    the scale view (``core.metrics``), whatever the alignment: t_rel after the least-squares
    scale, and that scale (gt / est)."""
    ms = metric_registry.registered()
    first = [m for m in ms if not m.scale_view]
    view = [m for m in ms if m.scale_view]
    rows = [["sequence", "estimated/frames", *(m.label for m in first), "segments", "align",
             *(m.label for m in view)]]  # fmt: skip
    for s in scores:
        r = s.result
        rows.append(
            [s.sequence, f"{s.estimated}/{s.frames}",
             *(m.format(r.value(m.name), m.precise_digits) for m in first), str(r.segments),
             r.align if r.align != "scale" else f"scale x{r.scale:.4f}",
             *(m.format(r.value(m.name), m.precise_digits) for m in view)]
        )  # fmt: skip
    lines = [text.table(rows)]
    for s in scores:
        if s.estimated < s.frames:
            lines.append(
                f"{s.sequence}: the estimate lacks {s.frames - s.estimated} of {s.frames} frames;"
                " segments touching them are not scored"
            )
    return "\n".join(lines)
