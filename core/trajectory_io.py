"""Trajectory files: KITTI pose files and TUM files, each reader beside its writer.

KITTI: one pose per line, 12 numbers, the row-major 3x4 matrix [R | t] of the camera-to-world
transform (T_w_cam, metres), frame i on line i. TUM: ``timestamp tx ty tz qx qy qz qw`` per line
(seconds, metres, Hamilton quaternion of camera-to-world, scalar last); ``#`` starts a comment.

Readers accept a path or an open text file, return float64 arrays of shape (N, 4, 4), and raise
:class:`~core.errors.PoseFileError` naming the file and line for malformed rows and for matrices
that are not rotations.
"""

from __future__ import annotations

import io
import os
from collections.abc import Iterator
from contextlib import contextmanager
from typing import IO

import numpy as np
from scipy.spatial.transform import Rotation

from core.errors import PoseFileError
from core.geometry import INPUT_TOLERANCE, first_non_rigid

PathOrFile = str | os.PathLike | IO[str]

# Tolerance on |R^T R - I| and |det R - 1|. KITTI ground truth is written with 6 significant
# digits (~1e-6 per entry), so the check must allow that while catching real garbage.
ROTATION_TOLERANCE = INPUT_TOLERANCE  # 1e-3


@contextmanager
def _open(source: PathOrFile, mode: str) -> Iterator[tuple[IO[str], str]]:
    name = str(source) if isinstance(source, (str, os.PathLike)) else None
    try:
        if name is not None:
            with open(source, mode, encoding="utf-8") as f:
                yield f, name
        else:
            yield source, getattr(source, "name", "<stream>")
    except UnicodeDecodeError as exc:  # a binary file given as a trajectory
        raise PoseFileError(
            f"{name or getattr(source, 'name', '<stream>')}: not a text pose file (byte "
            f"{exc.start} is not UTF-8); expected a KITTI or TUM trajectory"
        ) from None


def _check_finite(values, name: str, lineno: int) -> None:
    """A NaN or inf anywhere in a row is an error: a pose made of it would be dropped or
    propagated silently by everything downstream (a NaN row scored as a perfect 0 %)."""
    bad = [k for k, v in enumerate(values, start=1) if not np.isfinite(v)]
    if bad:
        raise PoseFileError(
            f"{name}:{lineno}: column {bad[0]} is {values[bad[0] - 1]} (not a finite number); "
            "fix or remove the row (a trajectory may skip frames: KITTI's 13-column form "
            "or TUM timestamps)"
        )


def _check_rigid(poses: list[np.ndarray], lines: list[int], name: str) -> None:
    """Every pose read is a rigid transform (``core.geometry``'s check, to the tolerance of
    files written with 6-7 significant digits); the error names the file and line."""
    found = first_non_rigid(np.stack(poses), ROTATION_TOLERANCE) if poses else None
    if found is not None:
        i, why = found
        raise PoseFileError(
            f"{name}:{lines[i]}: not a rotation: {why}; a pose must be a rigid camera-to-world "
            "transform"
        )


def read_kitti_poses(source: PathOrFile) -> np.ndarray:
    """Read a KITTI pose file into an (N, 4, 4) float64 array of camera-to-world transforms."""
    frames, poses = _read_kitti(source, indexed=False)
    return poses


def read_kitti_poses_indexed(source: PathOrFile) -> tuple[np.ndarray, np.ndarray]:
    """(frame indices (N,) int64, poses (N, 4, 4)) of a KITTI pose file with 12 numbers per row
    (frame = row number) or 13 (``frame_idx`` then the 12; the kitti-odom-eval result format,
    for trajectories that skip frames)."""
    return _read_kitti(source, indexed=True)


def _read_kitti(source: PathOrFile, indexed: bool) -> tuple[np.ndarray, np.ndarray]:
    rows, frames, lines = [], [], []
    allowed = (12, 13) if indexed else (12,)
    with _open(source, "r") as (f, name):
        for lineno, line in enumerate(f, start=1):
            fields = line.split()
            if not fields:
                continue
            if len(fields) not in allowed:
                what = "12 numbers per row (row-major 3x4 [R|t])" + (
                    " or 13 (frame index, then the 12)" if indexed else ""
                )
                raise PoseFileError(
                    f"{name}:{lineno}: KITTI pose files must have {what}, found {len(fields)}"
                )
            try:
                values = [float(v) for v in fields]
            except ValueError as exc:
                raise PoseFileError(f"{name}:{lineno}: not a number ({exc})") from None
            _check_finite(values, name, lineno)
            if len(values) == 13:
                frame, values = values[0], values[1:]
                if frame != int(frame) or frame < 0:
                    raise PoseFileError(f"{name}:{lineno}: frame index {frame} is not a count")
                frames.append(int(frame))
            else:
                frames.append(len(rows))
            T = np.eye(4)
            T[:3, :] = np.asarray(values).reshape(3, 4)
            rows.append(T)
            lines.append(lineno)
    _check_rigid(rows, lines, name)
    if not rows:
        return np.zeros(0, np.int64), np.zeros((0, 4, 4))
    idx = np.asarray(frames, dtype=np.int64)
    if np.any(np.diff(idx) <= 0):
        raise PoseFileError(f"{name}: frame indices must increase from row to row")
    return idx, np.stack(rows)


def write_kitti_poses(dest: PathOrFile, poses: np.ndarray, frames=None) -> None:
    """Write (N, 4, 4) or (N, 3, 4) camera-to-world poses as a KITTI pose file; with ``frames``
    (N,) increasing frame indices, 13 columns per row (the index first: the form
    :func:`read_kitti_poses_indexed` reads, for trajectories that skip frames)."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] not in ((4, 4), (3, 4)):
        raise PoseFileError(f"poses must have shape (N, 4, 4) or (N, 3, 4), got {poses.shape}")
    table = poses[:, :3, :].reshape(-1, 12)
    buf = io.StringIO()
    if frames is None:
        np.savetxt(buf, table, fmt="%.9e")
    else:
        frames = np.asarray(frames, dtype=np.int64)
        if frames.shape != (len(poses),) or np.any(np.diff(frames) <= 0) or np.any(frames < 0):
            raise PoseFileError(
                f"frames must be {len(poses)} increasing indices >= 0, got shape {frames.shape}"
            )
        np.savetxt(buf, np.column_stack([frames, table]), fmt=["%d"] + ["%.9e"] * 12)
    with _open(dest, "w") as (f, _):
        f.write(buf.getvalue())


def read_tum(source: PathOrFile) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory: returns (timestamps in seconds (N,), poses (N, 4, 4))."""
    stamps, rows = [], []
    with _open(source, "r") as (f, name):
        for lineno, line in enumerate(f, start=1):
            text = line.split("#", 1)[0].strip()
            if not text:
                continue
            fields = text.replace(",", " ").split()
            if len(fields) != 8:
                raise PoseFileError(
                    f"{name}:{lineno}: TUM files must have 8 numbers per row "
                    f"(timestamp tx ty tz qx qy qz qw), found {len(fields)}"
                )
            try:
                values = np.array([float(v) for v in fields])
            except ValueError as exc:
                raise PoseFileError(f"{name}:{lineno}: not a number ({exc})") from None
            _check_finite(values, name, lineno)
            q = values[4:]
            norm = np.linalg.norm(q)
            if not np.isfinite(norm) or abs(norm - 1.0) > 1e-2:
                raise PoseFileError(
                    f"{name}:{lineno}: quaternion has norm {norm:.4g}; expected a unit quaternion"
                )
            T = np.eye(4)
            T[:3, :3] = Rotation.from_quat(q / norm).as_matrix()
            T[:3, 3] = values[1:4]
            stamps.append(values[0])
            rows.append(T)
    if not rows:
        return np.zeros(0), np.zeros((0, 4, 4))
    return np.asarray(stamps), np.stack(rows)


def write_tum(dest: PathOrFile, timestamps_s: np.ndarray, poses: np.ndarray) -> None:
    """Write timestamps (seconds) and (N, 4, 4) camera-to-world poses as a TUM file."""
    poses = np.asarray(poses, dtype=np.float64)
    timestamps_s = np.asarray(timestamps_s, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(timestamps_s) != len(poses):
        raise PoseFileError(
            f"need N timestamps and (N, 4, 4) poses, got {timestamps_s.shape} and {poses.shape}"
        )
    q = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # x y z w
    table = np.column_stack([timestamps_s, poses[:, :3, 3], q])
    buf = io.StringIO()
    np.savetxt(buf, table, fmt="%.9f")
    with _open(dest, "w") as (f, _):
        f.write(buf.getvalue())
