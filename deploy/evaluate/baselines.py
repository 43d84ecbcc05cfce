"""Baselines scored beside every model, so that a number means something.

All three give (N-1, 4, 4) relative poses for a store sequence (KITTI camera axes: x right,
y down, z forward), composed and scored like a model's trajectory:

* ``zero_motion``: the camera never moves.
* ``constant_velocity``: every pair moves by the same relative pose, the mean pose6 of the
  *training* sequences' pairs (a model that learned nothing but the average step).
* ``classical_vo``: monocular geometric VO. Shi-Tomasi corners tracked with pyramidal KLT
  (forward-backward checked), the essential matrix by RANSAC (``cv2.findEssentialMat``) and
  ``cv2.recoverPose`` for R and the unit-length t, with the translation scaled to the ground
  truth's step length per pair, as monocular evaluations do (scale is unobservable from one
  camera). Where tracking fails (too few inliers) it repeats the previous step. Frames of a
  distorted lens are first undistorted into the same camera without its lens, through
  ``core.camera.canonical_frame``, the one resampling step training and inference use.

For a sequence with nothing to train on (``deploy infer`` on a short log), :func:`pair_baselines`
gives zero motion and ``constant_step``: constant velocity straight along the camera's forward
axis (+z) with the ground truth's own mean step length (an oracle for scale, not for shape).
"""

from __future__ import annotations

import cv2
import numpy as np

from core import geometry, metrics
from core.camera import CameraError, Pinhole, canonical_frame
from core.store import ClipStore

BASELINES = ("zero_motion", "constant_velocity", "classical_vo")


def zero_motion(n: int) -> np.ndarray:
    return np.tile(np.eye(4), (max(n - 1, 0), 1, 1))


def mean_step(store: ClipStore, sequences: list[str]) -> np.ndarray:
    """Mean relative pose6 over every pair with poses of ``sequences``."""
    steps = []
    for name in sequences:
        P = store.poses(name)
        ok = np.isfinite(P).all(axis=(1, 2))
        good = ok[:-1] & ok[1:]
        if good.any():
            rel = np.linalg.inv(P[:-1][good]) @ P[1:][good]
            steps.append(geometry.matrix_to_pose6(rel))
    if not steps:
        return np.zeros(6)
    return np.concatenate(steps).mean(axis=0)


def constant_velocity(n: int, step6: np.ndarray) -> np.ndarray:
    return np.tile(
        geometry.pose6_to_matrix(np.asarray(step6, dtype=np.float64)), (max(n - 1, 0), 1, 1)
    )


def constant_step(gt: np.ndarray) -> np.ndarray:
    """(N-1, 4, 4): every pair moves ``mean |t_gt|`` metres along +z (forward), no rotation; the
    mean is over the pairs with both poses (0 without any)."""
    steps = metrics.step_lengths(gt)
    steps = steps[np.isfinite(steps)]
    mean = float(steps.mean()) if len(steps) else 0.0
    return constant_velocity(len(gt), np.array([0.0, 0.0, mean, 0.0, 0.0, 0.0]))


def pair_baselines(gt: np.ndarray) -> dict[str, np.ndarray]:
    """Zero motion and constant step as (N, 4, 4) trajectories from the first ground-truth
    pose, named as the per-pair table shows them."""
    gt = np.asarray(gt, dtype=np.float64)
    start = gt[0] if np.isfinite(gt[0]).all() else None
    return {
        "zero motion": geometry.compose(zero_motion(len(gt)), start),
        "constant step": geometry.compose(constant_step(gt), start),
    }


def _cameras(store: ClipStore, name: str, width: int, height: int):
    """(the sequence's camera or None, the pinhole the tracker sees at width x height): the
    stored calibration without its lens, or, without a calibration, a plausible focal length
    (~64 deg field of view)."""
    from core.store.clips import sequence_camera

    try:
        cam = sequence_camera(store, name)
    except CameraError:
        f = 0.8 * width
        return None, Pinhole(f, f, width / 2, height / 2, width, height)
    pin = Pinhole(cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height).scaled(width, height)
    return cam, pin


def _K(pin: Pinhole) -> np.ndarray:
    return np.array([[pin.fx, 0, pin.cx], [0, pin.fy, pin.cy], [0, 0, 1.0]])


def _gray(store: ClipStore, name: str, pos: int, cam=None, pin=None) -> np.ndarray:
    img = store.image(name, pos)
    if cam is not None and cam.distorted:
        img = canonical_frame(img, cam, pin, f"{store.uri} {name} {pos}")
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)


def classical_vo(store: ClipStore, name: str, min_inliers: int = 12) -> np.ndarray:
    """KLT + essential matrix + recoverPose, scaled per pair by the ground truth's step."""
    n = store.num_frames(name)
    gt = store.poses(name)
    h, w = store.image(name, 0).shape[:2]
    cam, pin = _cameras(store, name, w, h)
    K = _K(pin)
    prev = _gray(store, name, 0, cam, pin)
    out = np.tile(np.eye(4), (max(n - 1, 0), 1, 1))
    last = np.eye(4)
    for i in range(1, n):
        cur = _gray(store, name, i, cam, pin)
        rel = _pair(prev, cur, K, min_inliers)
        if rel is None:
            rel = last.copy()
        step = gt[i - 1 : i + 1]
        if np.isfinite(step).all():
            true = np.linalg.inv(step[0]) @ step[1]
            norm = np.linalg.norm(rel[:3, 3])
            rel[:3, 3] *= np.linalg.norm(true[:3, 3]) / norm if norm > 0 else 0.0
        out[i - 1] = rel
        last, prev = rel, cur
    return out


def _pair(prev: np.ndarray, cur: np.ndarray, K: np.ndarray, min_inliers: int) -> np.ndarray | None:
    """Relative pose (camera i -> i+1 as T_i_{i+1}) with a unit translation, or None."""
    p0 = cv2.goodFeaturesToTrack(prev, maxCorners=600, qualityLevel=0.01, minDistance=7)
    if p0 is None or len(p0) < min_inliers:
        return None
    p1, st, _ = cv2.calcOpticalFlowPyrLK(prev, cur, p0, None, winSize=(21, 21), maxLevel=3)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(cur, prev, p1, None, winSize=(21, 21), maxLevel=3)
    good = (st[:, 0] == 1) & (st2[:, 0] == 1) & (np.linalg.norm(back - p0, axis=2)[:, 0] < 1.0)
    a, b = p0[good, 0], p1[good, 0]
    if len(a) < min_inliers or np.median(np.linalg.norm(a - b, axis=1)) < 0.3:
        return None  # too few tracks, or no parallax to measure (standing still)
    E, mask = cv2.findEssentialMat(a, b, K, method=cv2.RANSAC, prob=0.999, threshold=1.0)
    if E is None or E.shape != (3, 3):
        return None
    inliers, R, t, _ = cv2.recoverPose(E, a, b, K, mask=mask)
    if inliers < min_inliers:
        return None
    # recoverPose gives x_cur = R x_prev + t: the inverse is camera i+1 in camera i's frame.
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t[:, 0]
    return np.linalg.inv(T)


def baseline_trajectory(kind: str, store: ClipStore, name: str, train_sequences: list[str]):
    """(N, 4, 4) trajectory of baseline ``kind`` on a sequence, from its first ground-truth pose."""
    n = store.num_frames(name)
    if kind == "zero_motion":
        rel = zero_motion(n)
    elif kind == "constant_velocity":
        rel = constant_velocity(n, mean_step(store, train_sequences))
    elif kind == "classical_vo":
        rel = classical_vo(store, name)
    else:
        raise ValueError(f"baseline {kind!r}: expected one of {BASELINES}")
    gt = store.poses(name)
    start = gt[0] if np.isfinite(gt[0]).all() else None
    return geometry.compose(rel, start)
