"""Trajectory metrics: the KITTI odometry devkit's t_rel / r_rel, ATE and RPE. numpy only.

Poses are (N, 4, 4) camera-to-world transforms (KITTI camera axes, metres), ground truth ``gt``
and estimate ``est`` for the same N frames; an estimate may miss frames (rows of NaN), which
the segment metric skips as the devkit skips frames absent from a result file.

**KITTI (devkit ``evaluate_odometry.cpp``).** Path length ``d_i`` = cumulative ground-truth
distance. Segments start at every 10th frame ``f``; for each length L in 100, 200, ..., 800 m
the end frame ``l`` is the first whose ``d_l > d_f + L`` (no such frame: no segment). Error
pose ``E = inv(inv(P_f) P_l) @ (inv(G_f) G_l)``; rotation error = ``arccos((tr(E_R) - 1) / 2)``,
translation error = ``|E_t|``, both divided by L. ``t_rel`` = mean translation error x 100 (%),
``r_rel`` = mean rotation error in degrees x 100 (deg / 100 m), means over all segments of the
sequence. Segment speed = ``L / (0.1 (l - f + 1))`` m/s (KITTI's 10 Hz); errors by length
average the segments of each L and by speed those within 2 m/s of 2, 4, ..., 24 m/s, each kept
only with at least 3 segments, as the devkit's plots do.

**Alignment** (``align``): ``"none"``; ``"scale"`` (positions scaled by the least-squares factor
``sum(g . p) / sum(p . p)``); ``"se3"`` / ``"sim3"`` (Umeyama on positions, without / with
scale). Both trajectories are first re-based to the first estimated frame, as kitti-odom-eval
does: this changes nothing in the segment errors (they are relative) but fixes the origin the
alignment and ATE see. Monocular methods need ``scale`` or ``sim3``.

**ATE**: RMSE of position differences after alignment (m). **RPE** per frame pair: translation
(m) and rotation (deg) of ``inv(inv(P_i) P_{i+1}) @ (inv(G_i) G_{i+1})``.

**Scale, said plainly.** One camera cannot observe metric scale: a monocular model's step
lengths come from priors it learned (how far a car moves between frames, how large things
are). So every result also carries the *scale view*, whatever ``align`` was: ``scale_fit``, the
least-squares factor of the ``"scale"`` alignment (``> 1``: the estimate is too short), and
``t_rel_scale_aligned`` / ``ate_scale_aligned`` after it. A large t_rel with a small
scale-aligned t_rel is an error of scale; both large, an error of shape. Rotation errors do not
depend on scale (r_rel is the same either way). :func:`pair_errors` gives the same split per
frame pair, for sequences too short for any 100 m segment.

**More metrics.** :mod:`core.metric_registry` lists every metric a result carries: the KITTI
ones above (fields of :class:`KittiResult`) and any registered beyond them, which
:func:`kitti_metrics` computes into ``KittiResult.extra`` (:meth:`KittiResult.value` reads
either kind by name).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from core import metric_registry
from core.errors import GeometryError

LENGTHS = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
STEP = 10
FRAME_PERIOD_S = 0.1
SPEEDS = tuple(float(s) for s in range(2, 25, 2))
ALIGNMENTS = ("none", "scale", "se3", "sim3")


@dataclass
class Segments:
    """Every devkit segment of a sequence (one row each)."""

    first: np.ndarray  # (S,) int first frame
    length: np.ndarray  # (S,) float metres (L)
    t_err: np.ndarray  # (S,) translation error per metre
    r_err: np.ndarray  # (S,) rotation error, radians per metre
    speed: np.ndarray  # (S,) m/s
    t_err_scaled: np.ndarray | None = None  # (S,) t_err with the estimate's positions x scale

    def __len__(self) -> int:
        return int(self.first.shape[0])


@dataclass
class KittiResult:
    """The KITTI numbers of one sequence. ``t_rel`` %, ``r_rel`` deg / 100 m (NaN without
    segments), ``ate`` m, all after ``align``; ``scale``: the factor that alignment applied (1
    for none / se3); ``by_length`` / ``by_speed``: {L or speed: (t %, r deg/100 m, segments)}.

    The scale view (module docstring), whatever ``align`` was: ``scale_fit`` the least-squares
    factor on positions (gt / est; NaN when the estimate does not move), ``t_rel_scale_aligned``
    (%) and ``ate_scale_aligned`` (m) with the estimate's positions multiplied by it.

    ``extra``: {name: value} of the metrics registered beyond the KITTI ones
    (:mod:`core.metric_registry`), as :func:`kitti_metrics` computed them."""

    t_rel: float
    r_rel: float
    segments: int
    ate: float
    align: str
    scale: float
    by_length: dict[float, tuple[float, float, int]] = field(default_factory=dict)
    by_speed: dict[float, tuple[float, float, int]] = field(default_factory=dict)
    scale_fit: float = float("nan")
    t_rel_scale_aligned: float = float("nan")
    ate_scale_aligned: float = float("nan")
    extra: dict[str, float] = field(default_factory=dict)

    def value(self, name: str) -> float:
        """The registered metric ``name`` of this result (a KITTI field or an ``extra``); NaN
        for one registered after this result was computed."""
        if name in self.extra:
            return self.extra[name]
        if name in metric_registry.KITTI:
            return getattr(self, name)
        metric_registry.get(name)  # an unknown name is an error, not a missing value
        return float("nan")

    def as_dict(self) -> dict:
        return {
            "t_rel": self.t_rel,
            "r_rel": self.r_rel,
            "ate": self.ate,
            "segments": self.segments,
            "align": self.align,
            "scale": self.scale,
            "scale_fit": self.scale_fit,
            "t_rel_scale_aligned": self.t_rel_scale_aligned,
            "ate_scale_aligned": self.ate_scale_aligned,
            **self.extra,
            "by_length": {f"{k:g}": list(v) for k, v in self.by_length.items()},
            "by_speed": {f"{k:g}": list(v) for k, v in self.by_speed.items()},
        }


def _check_pair(gt, est) -> tuple[np.ndarray, np.ndarray]:
    gt = np.asarray(gt, dtype=np.float64)
    est = np.asarray(est, dtype=np.float64)
    if gt.ndim != 3 or gt.shape[1:] != (4, 4):
        raise GeometryError(f"ground truth must be (N, 4, 4) poses, got {gt.shape}")
    if est.shape != gt.shape:
        raise GeometryError(
            f"estimate has shape {est.shape} but the ground truth {gt.shape}: one pose per "
            "ground-truth frame is needed (NaN rows for frames without an estimate)"
        )
    if not np.isfinite(gt).all():
        raise GeometryError("ground truth has non-finite poses")
    return gt, est


def _inv(T: np.ndarray) -> np.ndarray:
    # A general 4x4 inverse, not the rigid shortcut (R^T): KITTI files round rotations to
    # 6-7 digits, and the devkit inverts them exactly; R^T moved r_rel by ~3e-4 relative.
    # Also LAPACK's, as the devkit's: a closed-form (adjugate) inverse, exact as well, moved
    # r_err of segments with little rotation error by up to 4e-10 relative (arccos near 1
    # amplifies a last-bit change of the trace), so make fewer of these calls instead.
    return np.linalg.inv(T)


def path_lengths(poses: np.ndarray) -> np.ndarray:
    """(N,) cumulative distance along the positions, from 0 (metres)."""
    p = poses[:, :3, 3]
    d = p[1:] - p[:-1]
    dist = np.zeros(max(len(poses), 1))  # [0.0] for no poses, as before
    np.cumsum(np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]), out=dist[1:])
    return dist


def _errors(E: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(translation, rotation in radians) of error poses E, summed in the devkit's order."""
    tx, ty, tz = E[:, 0, 3], E[:, 1, 3], E[:, 2, 3]
    cos = 0.5 * (E[:, 0, 0] + E[:, 1, 1] + E[:, 2, 2] - 1.0)
    return np.sqrt(tx * tx + ty * ty + tz * tz), np.arccos(np.clip(cos, -1.0, 1.0))


def _pose_errors(gt_a, gt_b, est_a, est_b) -> tuple[np.ndarray, np.ndarray]:
    """(translation, rotation in radians) of inv(inv(Pa) Pb) (inv(Ga) Gb), batched."""
    d_gt = _inv(gt_a) @ gt_b
    d_est = _inv(est_a) @ est_b
    return _errors(_inv(d_est) @ d_gt)


def _have(est: np.ndarray) -> np.ndarray:
    """(N,) whether each frame has an estimate (a finite pose)."""
    return np.isfinite(est).all(axis=(1, 2))


def kitti_segments(gt, est, lengths=LENGTHS, step: int = STEP) -> Segments:
    """The devkit's segment errors (see the module docstring); vectorised."""
    gt, est = _check_pair(gt, est)
    return _segments(gt, est, _have(est), lengths, step)


def _segments(gt, est, have, lengths, step: int, scale: float | None = None) -> Segments:
    n = len(gt)
    dist = path_lengths(gt)
    lengths = np.asarray(lengths, dtype=np.float64)
    firsts = np.arange(0, n, step)
    # (lengths, firsts): each row's keys ascend, which searchsorted is quick with
    last = np.searchsorted(dist, dist[firsts] + lengths[:, None], side="right").T
    ok = last < n  # (firsts, lengths); last: the first frame with d > d_f + L
    ok &= have[firsts, None]
    ok[ok] = have[last[ok]]
    rows, cols = np.nonzero(ok)  # by first frame, then by length
    F, L, last = firsts[rows], lengths[cols], last[ok]
    if len(F) == 0:
        z = np.zeros(0)
        return Segments(F, z, z, z, z, None if scale is None else z)
    # Up to 8 segments share a first frame: invert each used first frame once and gather.
    used = ok.any(axis=1)
    inv_gt = np.zeros((len(firsts), 4, 4))
    inv_est = np.zeros((len(firsts), 4, 4))
    inv_gt[used] = _inv(gt[firsts[used]])
    inv_est[used] = _inv(est[firsts[used]])
    d_gt = inv_gt[rows] @ gt[last]
    d_est = inv_est[rows] @ est[last]
    t, r = _errors(_inv(d_est) @ d_gt)
    speed = L / (FRAME_PERIOD_S * (last - F + 1))
    scaled = None
    if scale is not None:
        # |E_t| = |t_gt - t_est| (E = inv(d_est) d_gt, a rotation of that difference), and
        # scaling the estimate's positions scales its relative translations: no second pass.
        d = d_gt[:, :3, 3] - scale * d_est[:, :3, 3]
        scaled = np.sqrt(np.einsum("ij,ij->i", d, d)) / L
    return Segments(F, L, t / L, r / L, speed, scaled)


def umeyama(
    src: np.ndarray, dst: np.ndarray, with_scale: bool
) -> tuple[np.ndarray, np.ndarray, float]:
    """(R, t, s) minimising sum |dst - (s R src + t)|^2 for (N, 3) point sets (Umeyama 1991)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    var = (xs**2).sum() / len(src)
    s = float(np.trace(np.diag(D) @ S) / var) if with_scale and var > 0 else 1.0
    t = mu_d - s * R @ mu_s
    return R, t, s


def align(gt, est, how: str = "none") -> tuple[np.ndarray, np.ndarray, float]:
    """(gt, est) re-based to the first estimated frame, and est aligned per ``how``; the scale
    applied. Frames without an estimate stay NaN."""
    if how not in ALIGNMENTS:
        raise GeometryError(f"alignment {how!r}: expected one of {ALIGNMENTS}")
    gt, est = _check_pair(gt, est)
    have = np.isfinite(est).all(axis=(1, 2))
    if not have.any():
        raise GeometryError("the estimate has no finite pose")
    i0 = int(np.argmax(have))
    gt = _inv(gt[i0]) @ gt
    est = est.copy()
    est[have] = _inv(est[i0]) @ est[have]
    p, g = est[have, :3, 3], gt[have, :3, 3]
    scale = 1.0
    if how == "scale":
        denom = float((p * p).sum())
        scale = float((g * p).sum() / denom) if denom > 0 else 1.0
        est[have, :3, 3] *= scale
    elif how in ("se3", "sim3"):
        R, t, scale = umeyama(p, g, with_scale=how == "sim3")
        A = np.eye(4)
        A[:3, :3], A[:3, 3] = R, t
        est[have, :3, 3] *= scale
        est[have] = A @ est[have]
    return gt, est, scale


def ate(gt, est) -> float:
    """RMSE of the position differences over frames with an estimate (metres; no alignment:
    call :func:`align` first)."""
    gt, est = _check_pair(gt, est)
    have = _have(est)
    d = gt[have, :3, 3] - est[have, :3, 3]
    return float(np.sqrt((d**2).sum(axis=1).mean()))


def rpe(gt, est) -> tuple[np.ndarray, np.ndarray]:
    """Per consecutive frame pair: (translation error m, rotation error deg), NaN where either
    frame has no estimate."""
    gt, est = _check_pair(gt, est)
    t, r = _pose_errors(gt[:-1], gt[1:], est[:-1], est[1:])
    have = _have(est)
    ok = have[:-1] & have[1:]
    t[~ok] = np.nan
    r = np.degrees(r)
    r[~ok] = np.nan
    return t, r


def _grouped(values, keys, centres, width) -> dict[float, tuple[float, float, int]]:
    t, r = values
    centres = np.asarray(centres, dtype=np.float64)
    gap = np.subtract.outer(centres, keys)
    np.abs(gap, out=gap)
    member = gap < width  # (bins, segments)
    t_sum, r_sum, count = np.stack([t, r, np.ones_like(t)]) @ member.T.astype(np.float64)
    out = {}
    for c, ts, rs, k in zip(
        centres.tolist(), t_sum.tolist(), r_sum.tolist(), count.tolist(), strict=True
    ):
        if k > 2.5:  # the devkit keeps a bin only with at least 3 segments
            out[c] = (ts / k * 100, float(np.degrees(rs / k)) * 100, int(k))
    return out


def _rebased_positions(gt, est, have) -> tuple[np.ndarray, np.ndarray]:
    """(gt, est) positions of the frames with an estimate after :func:`align`'s re-basing with
    ``how="none"``: (M, 3) each, without composing whole matrices."""
    i0 = int(np.argmax(have))
    Gi, Pi = _inv(gt[i0]), _inv(est[i0])
    g = gt[have, :3, 3] @ Gi[:3, :3].T + Gi[:3, 3]
    p = est[have, :3, 3] @ Pi[:3, :3].T + Pi[:3, 3]
    return g, p


def _rms(d: np.ndarray) -> float:
    return float(np.sqrt(np.einsum("ij,ij->i", d, d).mean()))


def scale_fit(g: np.ndarray, p: np.ndarray) -> float:
    """The least-squares factor ``sum(g . p) / sum(p . p)`` taking estimated positions ``p``
    onto ground-truth positions ``g`` (M, 3), as the ``"scale"`` alignment applies it; NaN
    when the estimate does not move (no factor makes it)."""
    denom = float((p * p).sum())
    return float((g * p).sum() / denom) if denom > 0 else float("nan")


def kitti_metrics(gt, est, how: str = "none") -> KittiResult:
    """t_rel, r_rel (mean over all segments), ATE, the errors by length and by speed, and every
    metric registered beyond them (``extra``; :mod:`core.metric_registry`)."""
    result = _kitti(gt, est, how)
    more = metric_registry.extras()
    if more:
        g, e = _check_pair(gt, est)
        result.extra = {m.name: float(m.compute(g, e, result)) for m in more}
    return result


def _kitti(gt, est, how: str) -> KittiResult:
    """The KITTI numbers of :func:`kitti_metrics`."""
    if how == "none":
        # align(..., "none") only re-bases, which the (relative) segment errors do not see:
        # score the poses as given and re-base just the positions the ATE needs.
        g, e = _check_pair(gt, est)
        have = _have(e)
        if not have.any():
            raise GeometryError("the estimate has no finite pose")
        scale = 1.0
        gp, ep = _rebased_positions(g, e, have)
        ate_m = _rms(gp - ep)
        fit = scale_fit(gp, ep)
        seg = _segments(g, e, have, LENGTHS, STEP, 1.0 if fit != fit else fit)
        view = (fit, _mean_pct(seg.t_err_scaled), _rms(gp - (1.0 if fit != fit else fit) * ep))
    else:
        g, e, scale = align(gt, est, how)
        have = _have(e)
        ate_m = ate(g, e)
        seg = _segments(g, e, have, LENGTHS, STEP)
        if how == "scale":
            view = (scale if float((e[have, :3, 3] ** 2).sum()) > 0 else float("nan"),
                    _mean_pct(seg.t_err), ate_m)  # fmt: skip
        else:  # the scale view is of the unaligned estimate: score it that way too
            r = _kitti(gt, est, "none")
            view = (r.scale_fit, r.t_rel_scale_aligned, r.ate_scale_aligned)
    t_rel = _mean_pct(seg.t_err)
    r_rel = float(np.degrees(seg.r_err.mean()) * 100) if len(seg) else float("nan")
    return KittiResult(
        t_rel=t_rel,
        r_rel=r_rel,
        segments=len(seg),
        ate=ate_m,
        align=how,
        scale=scale,
        by_length=_grouped((seg.t_err, seg.r_err), seg.length, LENGTHS, 1.0),
        by_speed=_grouped((seg.t_err, seg.r_err), seg.speed, SPEEDS, 2.0),
        scale_fit=view[0],
        t_rel_scale_aligned=view[1],
        ate_scale_aligned=view[2],
    )


def _mean_pct(t_err: np.ndarray) -> float:
    """Mean translation error per metre as t_rel (%); NaN without segments."""
    return float(t_err.mean() * 100) if len(t_err) else float("nan")


MIN_STEP_M = 1e-6
"""A ground-truth step shorter than this (m) has no scale ratio: the camera stood still."""


@dataclass
class PairErrors:
    """Errors of each consecutive frame pair ``i -> i+1`` (``N - 1`` rows; NaN where either
    frame has no estimate): ``t_err`` m, the norm of the difference of the relative
    translations (``|t_gt - t_est|``, as :func:`rpe`); ``r_err`` deg, the angle of the
    relative-rotation difference (``inv(R_est) R_gt``); ``scale_ratio`` = ``|t_est| / |t_gt|``
    (1: the right step length; NaN where the camera stood still); ``step`` = ``|t_gt|`` m."""

    t_err: np.ndarray
    r_err: np.ndarray
    scale_ratio: np.ndarray
    step: np.ndarray

    def __len__(self) -> int:
        return int(self.t_err.shape[0])


def step_lengths(poses) -> np.ndarray:
    """(N-1,) length of each relative translation ``inv(P_i) P_{i+1}`` (m; NaN where a pose is
    missing)."""
    P = np.asarray(poses, dtype=np.float64)
    if len(P) < 2:
        return np.zeros(0)
    # |t| of inv(P_i) P_{i+1} is the distance between the positions (a rotation does not
    # change a length), so no inverses are needed
    return np.linalg.norm(P[1:, :3, 3] - P[:-1, :3, 3], axis=1)


def pair_errors(gt, est) -> PairErrors:
    """Per-pair translation, rotation and scale errors of ``est`` against ``gt`` (see
    :class:`PairErrors`); the measure for sequences too short for the segment metric."""
    t, r = rpe(gt, est)
    step = step_lengths(gt)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = step_lengths(est) / step
    ratio[~(step >= MIN_STEP_M)] = np.nan
    return PairErrors(t, r, ratio, step)
