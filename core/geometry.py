"""SE(3) geometry for visual odometry: poses, 6-vectors, composition, flips and time reversal.

Conventions
-----------
*Poses* are 4x4 homogeneous float64 matrices ``[[R, t], [0, 0, 0, 1]]``. Absolute poses are
camera-to-world, ``T_w_cam`` (KITTI convention: camera x right, y down, z forward; metres), so
``T @ [p_cam, 1] = [p_world, 1]``.

*Relative poses*: for a trajectory ``P`` of N absolute poses, pair i has
``T_rel_i = inv(P_i) @ P_{i+1}`` (frame i+1 expressed in camera i). Composition walks the other
way: ``P_0 = start`` (identity by default) and ``P_{i+1} = P_i @ T_rel_i``.

*pose6* is the 6-vector ``(tx, ty, tz, rx, ry, rz)``: the translation ``t`` in metres, then Euler
angles in radians with ``R = Rz(rz) @ Ry(ry) @ Rx(rx)``, i.e.
``scipy.spatial.transform.Rotation.from_euler("xyz", [rx, ry, rz])`` (lower case = extrinsic
axes: rotate about the fixed x, then y, then z). For a camera driving forward, ``ry`` is yaw
(about the down axis), ``rx`` pitch and ``rz`` roll. :func:`matrix_to_pose6` returns
``rx, rz`` in ``(-pi, pi]`` and ``ry`` in ``[-pi/2, pi/2]``. The representation is singular at
``|ry| = pi/2`` (gimbal lock: only ``rx - rz`` or ``rx + rz`` is determined; scipy then warns and
sets ``rz = 0``). That never matters for car motion, whose per-frame angles are small, but do not
use pose6 for absolute orientations of arbitrary trajectories.

*Horizontal image flip* (mirror about the camera's y-z plane): with ``M = diag(-1, 1, 1, 1)`` the
flipped pose is the mirror conjugation ``M @ T @ M``, for absolute and relative poses alike (it
commutes with products and inverses, so flipping every relative pose flips the trajectory). On a
pose6 it is ``(-tx, ty, tz, rx, -ry, -rz)``: conjugating a rotation by a reflection reverses its
angle and mirrors its axis, which leaves rotations about x alone and negates those about y and z.

*Time reversal* of a clip of N relative poses: reversed order, each inverted,
``rev[j] = inv(rel[N - 1 - j])``; composing ``rev`` from the last absolute pose walks the
trajectory backwards.

Validation
----------
The numpy functions take anything array-like, return float64, and raise
:class:`~core.errors.GeometryError` for a wrong shape (the message gives the shape expected) or
non-finite values. Functions that rely on ``R`` being a rotation (:func:`invert`,
:func:`relative_poses`, :func:`compose`, :func:`reverse_relative`, :func:`matrix_to_pose6`,
:func:`interpolate_poses`) also reject matrices that are not rigid transforms within
:data:`INPUT_TOLERANCE`, loose enough for KITTI files written with 6-7 significant digits.
:func:`is_rigid` / :func:`check_poses` apply a strict tolerance (default
:data:`RIGID_TOLERANCE`). The torch functions check shapes only: they run inside the loss.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from core.errors import GeometryError


class _LazyTorch:
    """torch, imported on first use: ingest workers use the numpy half of this module only and
    should not pay torch's import (seconds) in every new process."""

    def __getattr__(self, name):
        import torch as _torch

        return getattr(_torch, name)


torch = _LazyTorch()

__all__ = [
    "INPUT_TOLERANCE",
    "RIGID_TOLERANCE",
    "check_poses",
    "scale_intrinsics",
    "compose",
    "compose_torch",
    "interpolate_poses",
    "invert",
    "is_rigid",
    "matrix_to_pose6",
    "matrix_to_pose6_torch",
    "mirror_x",
    "mirror_x_pose6",
    "mirror_x_pose6_torch",
    "pose6_to_matrix",
    "pose6_to_matrix_torch",
    "relative_poses",
    "reverse_relative",
    "reverse_relative_pose6",
    "reverse_relative_pose6_torch",
]

#: Default tolerance of :func:`is_rigid` / :func:`check_poses` on ``|R^T R - I|``, ``|det R - 1|``
#: and the bottom row ``[0, 0, 0, 1]``.
RIGID_TOLERANCE = 1e-6

#: Tolerance of the sanity check the other numpy functions apply to their matrix inputs. Matches
#: the one :mod:`core.trajectory_io` applies to pose files (KITTI ground truth is rounded).
INPUT_TOLERANCE = 1e-3

# Signs of the mirror conjugation M @ T @ M with M = diag(-1, 1, 1, 1): entry (i, j) is multiplied
# by s_i * s_j.
_MIRROR_SIGNS = np.array([-1.0, 1.0, 1.0, 1.0])
_MIRROR_MATRIX_SIGNS = np.outer(_MIRROR_SIGNS, _MIRROR_SIGNS)
_MIRROR_POSE6_SIGNS = np.array([-1.0, 1.0, 1.0, 1.0, -1.0, -1.0])


# --------------------------------------------------------------------------------------------------
# Validation


def _as_array(x, name: str) -> np.ndarray:
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise GeometryError(f"{name}: cannot be read as a float64 array ({exc})") from None
    return arr


def _matrices(T, name: str, expected: str = "(..., 4, 4)", ndim: int | None = None) -> np.ndarray:
    """``T`` as float64 with shape ``(..., 4, 4)`` (exactly ``ndim`` dims if given), finite."""
    arr = _as_array(T, name)
    if arr.ndim < 2 or arr.shape[-2:] != (4, 4) or (ndim is not None and arr.ndim != ndim):
        raise GeometryError(
            f"{name}: expected shape {expected} (4x4 homogeneous transforms), got {arr.shape}"
        )
    if not np.isfinite(arr).all():
        raise GeometryError(f"{name}: contains NaN or infinite values")
    return arr


def _vectors(v, name: str, expected: str = "(..., 6)", ndim_min: int = 1) -> np.ndarray:
    """``v`` as float64 with shape ``(..., 6)`` and at least ``ndim_min`` dims, finite."""
    arr = _as_array(v, name)
    if arr.ndim < ndim_min or arr.shape[-1] != 6:
        raise GeometryError(
            f"{name}: expected shape {expected} (tx, ty, tz, rx, ry, rz), got {arr.shape}"
        )
    if not np.isfinite(arr).all():
        raise GeometryError(f"{name}: contains NaN or infinite values")
    return arr


def first_non_rigid(T: np.ndarray, tol: float) -> tuple[int, str] | None:
    """(flat index, why) of the first matrix of the finite ``(..., 4, 4)`` array ``T`` that is
    not a rigid transform within ``tol`` (bottom row, orthonormality, det = +1), or None. The
    one rigidity check: the SE(3) functions and the pose-file readers both use it."""
    if T.size == 0:
        return None
    found = None
    for values, what in zip(
        _rigidity_errors(T),
        (
            "bottom row differs from [0, 0, 0, 1] by",
            "3x3 part is not orthonormal: |R^T R - I| =",
            "3x3 part is not a proper rotation: |det R - 1| =",
        ),
        strict=True,
    ):
        bad = np.flatnonzero(~(values <= tol))  # NaN counts as bad
        if bad.size and (found is None or bad[0] < found[0]):
            i = int(bad[0])
            found = (
                i,
                f"{what} {values[i]:.3g} > tolerance {tol:g} ({bad.size} bad of {values.size})",
            )
    return found


def _rigidity_errors(T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per matrix of ``(..., 4, 4)`` ``T`` (flattened): how far its bottom row is from
    [0, 0, 0, 1], max |R^T R - I| and |det R - 1|."""
    flat = T.reshape(-1, 4, 4)
    bottom = np.abs(flat[:, 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1)
    R = flat[:, :3, :3]
    ortho = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max(axis=(1, 2))
    det = np.abs(np.linalg.det(R) - 1.0)
    return bottom, ortho, det


def rigid_mask(T, tol: float = INPUT_TOLERANCE) -> np.ndarray:
    """``(N,)`` bool of ``(N, 4, 4)`` ``T``: which matrices are finite rigid transforms within
    ``tol`` (the test of :func:`first_non_rigid`, one answer a matrix instead of the first
    failure). Checking a sequence's poses once this way is what lets
    :func:`relative_pose6` skip the checks clip by clip."""
    T = _as_array(T, "T")
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise GeometryError(f"T: expected shape (N, 4, 4), got {T.shape}")
    ok = np.isfinite(T).all(axis=(1, 2))
    if ok.any():
        bottom, ortho, det = _rigidity_errors(T[ok])
        ok[ok] = (bottom <= tol) & (ortho <= tol) & (det <= tol)
    return ok


def _rigidity_problem(T: np.ndarray, tol: float) -> str | None:
    """Why the finite ``(..., 4, 4)`` array ``T`` is not a stack of rigid transforms, or None."""
    found = first_non_rigid(T, tol)
    if found is None:
        return None
    i, why = found
    index = tuple(int(k) for k in np.unravel_index(i, T.shape[:-2]))
    where = f"matrix {index}" if T.ndim > 2 else "matrix"
    return f"{where}: {why}; expected rigid 4x4 transforms [R t; 0 0 0 1]"


def _rigid(T, name: str, expected: str = "(..., 4, 4)", ndim: int | None = None) -> np.ndarray:
    arr = _matrices(T, name, expected, ndim)
    problem = _rigidity_problem(arr, INPUT_TOLERANCE)
    if problem is not None:
        raise GeometryError(f"{name}: {problem}")
    return arr


def is_rigid(T, tol: float = RIGID_TOLERANCE) -> bool:
    """True when ``T`` is a (stack of) finite rigid 4x4 transforms of shape ``(..., 4, 4)``.

    Checks the shape, finiteness, ``|R^T R - I|``, ``|det R - 1|`` and the bottom row
    ``[0, 0, 0, 1]``, each within ``tol``. Anything else, including a wrong shape, gives False;
    :func:`check_poses` says what is wrong instead.
    """
    try:
        arr = _matrices(T, "T")
    except GeometryError:
        return False
    return _rigidity_problem(arr, tol) is None


def check_poses(T, name: str = "poses", tol: float = RIGID_TOLERANCE) -> np.ndarray:
    """Return ``T`` as a float64 ``(..., 4, 4)`` array, or raise GeometryError saying what is wrong.

    Same checks as :func:`is_rigid`. Note that poses read from KITTI files (rounded to ~7
    significant digits) may need ``tol=INPUT_TOLERANCE``.
    """
    arr = _matrices(T, name)
    problem = _rigidity_problem(arr, tol)
    if problem is not None:
        raise GeometryError(f"{name}: {problem}")
    return arr


# --------------------------------------------------------------------------------------------------
# Representations


def pose6_to_matrix(v) -> np.ndarray:
    """``(..., 6)`` pose6 vectors ``(tx, ty, tz, rx, ry, rz)`` -> ``(..., 4, 4)`` transforms."""
    v = _vectors(v, "pose6")
    lead = v.shape[:-1]
    flat = v.reshape(-1, 6)
    T = np.zeros((flat.shape[0], 4, 4))
    # R = Rz(rz) Ry(ry) Rx(rx), scipy's from_euler("xyz") written out: the same numbers, without
    # scipy's per-call overhead (~0.15 ms), which streaming inference pays once per frame
    cx, cy, cz = np.cos(flat[:, 3]), np.cos(flat[:, 4]), np.cos(flat[:, 5])
    sx, sy, sz = np.sin(flat[:, 3]), np.sin(flat[:, 4]), np.sin(flat[:, 5])
    T[:, 0, 0], T[:, 0, 1], T[:, 0, 2] = cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx
    T[:, 1, 0], T[:, 1, 1], T[:, 1, 2] = sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx
    T[:, 2, 0], T[:, 2, 1], T[:, 2, 2] = -sy, cy * sx, cy * cx
    T[:, :3, 3] = flat[:, :3]
    T[:, 3, 3] = 1.0
    return T.reshape(*lead, 4, 4)


def matrix_to_pose6(T) -> np.ndarray:
    """``(..., 4, 4)`` rigid transforms -> ``(..., 6)`` pose6 vectors.

    Angles come back with ``rx, rz`` in ``(-pi, pi]`` and ``ry`` in ``[-pi/2, pi/2]``; at gimbal
    lock (``|ry| = pi/2``) scipy warns and sets ``rz = 0``.
    """
    T = _rigid(T, "T")
    lead = T.shape[:-2]
    flat = T.reshape(-1, 4, 4)
    out = np.zeros((flat.shape[0], 6))
    out[:, :3] = flat[:, :3, 3]
    if flat.shape[0]:
        out[:, 3:] = Rotation.from_matrix(flat[:, :3, :3]).as_euler("xyz")
    return out.reshape(*lead, 6)


# --------------------------------------------------------------------------------------------------
# Algebra


def _invert(T: np.ndarray) -> np.ndarray:
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ T[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1.0
    return out


invert_rigid = _invert
"""Closed-form inverse of (..., 4, 4) transforms already known to be rigid, unchecked (NaN
rows stay NaN): :func:`invert` without its rigidity check, for callers that validated once."""


def scale_intrinsics(
    fx: float, fy: float, cx: float, cy: float, sx: float, sy: float
) -> tuple[float, float, float, float]:
    """Pinhole intrinsics (pixels) of an image resized by (sx, sy): focal lengths scale, and
    the principal point scales about pixel centres (x -> (x + 0.5) * s - 0.5), not corners."""
    if sx == 1 and sy == 1:
        return fx, fy, cx, cy  # exactly, without a round trip through the +-0.5
    return fx * sx, fy * sy, (cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5


def invert(T) -> np.ndarray:
    """Inverse of ``(..., 4, 4)`` rigid transforms in closed form: ``[R^T, -R^T t]``."""
    return _invert(_rigid(T, "T"))


def relative_poses(poses) -> np.ndarray:
    """``(N, 4, 4)`` absolute poses -> ``(N - 1, 4, 4)`` relative ``inv(P_i) @ P_{i+1}``."""
    P = _rigid(poses, "poses", "(N, 4, 4) with N >= 1", ndim=3)
    if P.shape[0] == 0:
        raise GeometryError("poses: expected shape (N, 4, 4) with N >= 1, got (0, 4, 4)")
    rel = _invert(P[:-1]) @ P[1:]
    rel[:, 3, :] = (0.0, 0.0, 0.0, 1.0)
    return rel


def relative_pose6(poses: np.ndarray, reverse: bool = False, mirror: bool = False) -> np.ndarray:
    """``(N, 4, 4)`` absolute poses, already known rigid (:func:`rigid_mask`) -> the ``(N - 1,
    6)`` pose6 of their relative motions, time-reversed (:func:`reverse_relative`) and/or
    mirrored (:func:`mirror_x`) as a clip's augmentations ask: the training targets of one clip.

    Equal, bit for bit, to ``matrix_to_pose6(mirror_x(reverse_relative(relative_poses(P))))``
    without each step's input checks (the same operations on each matrix)."""
    out = pair_pose6(poses[:-1], poses[1:], invert=reverse, mirror=mirror)
    return out[::-1] if reverse else out


def pair_pose6(
    first: np.ndarray, second: np.ndarray, invert: bool = False, mirror: bool = False
) -> np.ndarray:
    """pose6 of ``inv(first_i) @ second_i`` for ``(M, 4, 4)`` poses known rigid, of its inverse
    with ``invert``, mirrored (:func:`mirror_x`) with ``mirror``: ``(M, 6)``. Each pair on its
    own, so a table of every pair of a sequence gives any clip's :func:`relative_pose6` by
    indexing, bit for bit."""
    rel = _invert(first) @ second
    rel[:, 3, :] = (0.0, 0.0, 0.0, 1.0)
    if invert:
        rel = _invert(rel)
    if mirror:
        rel = rel * _MIRROR_MATRIX_SIGNS
    out = np.zeros((rel.shape[0], 6))
    out[:, :3] = rel[:, :3, 3]
    if rel.shape[0]:
        out[:, 3:] = Rotation.from_matrix(rel[:, :3, :3]).as_euler("xyz")
    return out


def compose(rel, start=None) -> np.ndarray:
    """``(N - 1, 4, 4)`` relative poses -> ``(N, 4, 4)`` absolute poses from ``start``.

    ``P_0 = start`` (identity if None), ``P_{i+1} = P_i @ rel_i``: the cumulative product,
    evaluated in order (left to right) like a trajectory integration.
    """
    rel = _rigid(rel, "rel", "(N - 1, 4, 4)", ndim=3)
    P0 = np.eye(4) if start is None else _rigid(start, "start", "(4, 4)", ndim=2)
    n = rel.shape[0]
    # Force exact bottom rows (the inputs are only checked to INPUT_TOLERANCE) so that errors there
    # cannot leak into R and t, then multiply in place: ~3 us per step.
    steps = rel.copy()
    steps[:, 3, :] = (0.0, 0.0, 0.0, 1.0)
    out = np.empty((n + 1, 4, 4))
    out[0] = P0
    out[0, 3, :] = (0.0, 0.0, 0.0, 1.0)
    for i in range(n):
        np.matmul(out[i], steps[i], out=out[i + 1])
    return out


# --------------------------------------------------------------------------------------------------
# Augmentations: horizontal flip and time reversal


def mirror_x(T) -> np.ndarray:
    """Horizontal flip ``M @ T @ M`` with ``M = diag(-1, 1, 1, 1)`` of ``(..., 4, 4)`` poses."""
    return _matrices(T, "T") * _MIRROR_MATRIX_SIGNS


def mirror_x_pose6(v) -> np.ndarray:
    """Horizontal flip of ``(..., 6)`` pose6 vectors: ``(-tx, ty, tz, rx, -ry, -rz)``."""
    return _vectors(v, "pose6") * _MIRROR_POSE6_SIGNS


def reverse_relative(rel) -> np.ndarray:
    """Time reversal of ``(..., N, 4, 4)`` relative poses: ``rev[j] = inv(rel[N - 1 - j])``."""
    rel = _rigid(rel, "rel", "(..., N, 4, 4)")
    if rel.ndim < 3:
        raise GeometryError(f"rel: expected shape (..., N, 4, 4), got {rel.shape}")
    return _invert(rel[..., ::-1, :, :])


def reverse_relative_pose6(v) -> np.ndarray:
    """Time reversal of ``(..., N, 6)`` relative pose6 vectors (reversed order, each inverted)."""
    v = _vectors(v, "pose6", "(..., N, 6)", ndim_min=2)
    return matrix_to_pose6(_invert(pose6_to_matrix(v[..., ::-1, :])))


# --------------------------------------------------------------------------------------------------
# Interpolation


def interpolate_poses(times, poses, query) -> np.ndarray:
    """Poses at ``query`` times ``(M,)`` from samples ``poses (N, 4, 4)`` at ``times (N,)``.

    Linear in translation, spherical-linear (scipy ``Slerp``) in rotation. ``times`` must be
    strictly increasing; a query outside ``[times[0], times[-1]]`` raises GeometryError (gaps are
    the caller's business).
    """
    times = _as_array(times, "times")
    query = _as_array(query, "query")
    P = _rigid(poses, "poses", "(N, 4, 4)", ndim=3)
    if times.ndim != 1 or times.shape[0] != P.shape[0] or times.shape[0] == 0:
        raise GeometryError(
            f"times: expected shape (N,) with N = len(poses) >= 1, got times {times.shape} "
            f"and poses {P.shape}"
        )
    if query.ndim != 1:
        raise GeometryError(f"query: expected shape (M,), got {query.shape}")
    if not (np.isfinite(times).all() and np.isfinite(query).all()):
        raise GeometryError("times and query must be finite")
    if np.any(np.diff(times) <= 0):
        i = int(np.flatnonzero(np.diff(times) <= 0)[0])
        raise GeometryError(
            f"times: must be strictly increasing, but times[{i}] = {float(times[i])!r} "
            f">= times[{i + 1}] = {float(times[i + 1])!r}"
        )
    outside = (query < times[0]) | (query > times[-1])
    if outside.any():
        q = float(query[np.flatnonzero(outside)[0]])
        raise GeometryError(
            f"query: {int(outside.sum())} query time(s) outside the sampled range "
            f"[{float(times[0])!r}, {float(times[-1])!r}], first {q!r}"
        )
    out = np.zeros((query.shape[0], 4, 4))
    out[:, 3, 3] = 1.0
    if query.shape[0] == 0:
        return out
    if times.shape[0] == 1:  # every query equals times[0]
        out[:] = P[0]
        return out
    for k in range(3):
        out[:, k, 3] = np.interp(query, times, P[:, k, 3])
    slerp = Slerp(times, Rotation.from_matrix(P[:, :3, :3]))
    out[:, :3, :3] = slerp(query).as_matrix()
    # Slerp returns the projected sample rotations at the sample times; return the samples
    # themselves there so that interpolation at a sample is exact.
    idx = np.searchsorted(times, query)
    idx_c = np.minimum(idx, times.shape[0] - 1)
    exact = times[idx_c] == query
    out[exact] = P[idx_c[exact]]
    return out


# --------------------------------------------------------------------------------------------------
# Torch (differentiable, batched; shapes are checked, values are not)


def _check_last(v: torch.Tensor, size: int, name: str, expected: str, ndim_min: int = 1) -> None:
    if not isinstance(v, torch.Tensor):
        raise GeometryError(f"{name}: expected a torch.Tensor of shape {expected}, got {type(v)}")
    if v.ndim < ndim_min or v.shape[-1] != size:
        raise GeometryError(f"{name}: expected shape {expected}, got {tuple(v.shape)}")


def _check_matrices_torch(T: torch.Tensor, name: str, expected: str, ndim_min: int = 2) -> None:
    if not isinstance(T, torch.Tensor):
        raise GeometryError(f"{name}: expected a torch.Tensor of shape {expected}, got {type(T)}")
    if T.ndim < ndim_min or tuple(T.shape[-2:]) != (4, 4):
        raise GeometryError(f"{name}: expected shape {expected}, got {tuple(T.shape)}")


def _homogeneous_torch(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``R (..., 3, 3)`` and ``t (..., 3)`` -> ``(..., 4, 4)`` without in-place writes."""
    top = torch.cat([R, t.unsqueeze(-1)], dim=-1)
    bottom = torch.zeros(*R.shape[:-2], 1, 4, dtype=R.dtype, device=R.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def pose6_to_matrix_torch(v: torch.Tensor) -> torch.Tensor:
    """``(..., 6)`` pose6 -> ``(..., 4, 4)``, ``R = Rz(rz) @ Ry(ry) @ Rx(rx)``; differentiable."""
    _check_last(v, 6, "pose6", "(..., 6)")
    t = v[..., :3]
    rx, ry, rz = v[..., 3], v[..., 4], v[..., 5]
    cx, sx = torch.cos(rx), torch.sin(rx)
    cy, sy = torch.cos(ry), torch.sin(ry)
    cz, sz = torch.cos(rz), torch.sin(rz)
    R = torch.stack(
        [
            torch.stack([cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx], dim=-1),
            torch.stack([sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx], dim=-1),
            torch.stack([-sy, cy * sx, cy * cx], dim=-1),
        ],
        dim=-2,
    )
    return _homogeneous_torch(R, t)


def matrix_to_pose6_torch(T: torch.Tensor) -> torch.Tensor:
    """``(..., 4, 4)`` rigid transforms -> ``(..., 6)`` pose6 via atan2; differentiable.

    Same ranges as :func:`matrix_to_pose6` away from gimbal lock; at ``|ry| = pi/2`` the result is
    not meaningful (and the gradient of ``ry`` is infinite).
    """
    _check_matrices_torch(T, "T", "(..., 4, 4)")
    R = T[..., :3, :3]
    rx = torch.atan2(R[..., 2, 1], R[..., 2, 2])
    ry = torch.atan2(-R[..., 2, 0], torch.sqrt(R[..., 0, 0] ** 2 + R[..., 1, 0] ** 2))
    rz = torch.atan2(R[..., 1, 0], R[..., 0, 0])
    return torch.cat([T[..., :3, 3], torch.stack([rx, ry, rz], dim=-1)], dim=-1)


def compose_torch(rel: torch.Tensor) -> torch.Tensor:
    """``(B, N, 4, 4)`` relative poses -> ``(B, N + 1, 4, 4)`` absolute poses from identity."""
    _check_matrices_torch(rel, "rel", "(B, N, 4, 4)")
    if rel.ndim != 4:
        raise GeometryError(f"rel: expected shape (B, N, 4, 4), got {tuple(rel.shape)}")
    B, N = rel.shape[:2]
    P = torch.eye(4, dtype=rel.dtype, device=rel.device).expand(B, 4, 4)
    out = [P]
    for i in range(N):
        P = P @ rel[:, i]
        out.append(P)
    return torch.stack(out, dim=1)


def mirror_x_pose6_torch(v: torch.Tensor) -> torch.Tensor:
    """Horizontal flip of ``(..., 6)`` pose6: ``(-tx, ty, tz, rx, -ry, -rz)``."""
    _check_last(v, 6, "pose6", "(..., 6)")
    return v * torch.as_tensor(_MIRROR_POSE6_SIGNS, dtype=v.dtype, device=v.device)


def reverse_relative_pose6_torch(v: torch.Tensor) -> torch.Tensor:
    """Time reversal of ``(B, N, 6)`` (or ``(..., N, 6)``) relative pose6: reversed, inverted."""
    _check_last(v, 6, "pose6", "(B, N, 6)", ndim_min=2)
    T = pose6_to_matrix_torch(torch.flip(v, dims=[-2]))
    Rt = T[..., :3, :3].transpose(-1, -2)
    t_inv = -(Rt @ T[..., :3, 3:4]).squeeze(-1)
    return matrix_to_pose6_torch(_homogeneous_torch(Rt, t_inv))
