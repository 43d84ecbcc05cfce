"""Camera poses for the frames of a log: frame conventions, association by time, pose files.

All poses are camera-to-world 4x4 float64 matrices of the camera *optical* frame (KITTI axes:
x right, y down, z forward; metres). A pose topic in an MCAP is taken to be exactly that. Logs
that publish the pose of a ROS body / ``camera_link`` frame (REP 103: x forward, y left, z up)
are converted with :func:`body_to_optical`, which right-multiplies the fixed rotation
``R_body_optical`` (optical axes expressed in body axes). The world frame is left as the log's
own (often ENU for ROS logs); only the camera-side axes change.
"""

from __future__ import annotations

import os
from decimal import Decimal

import numpy as np

from core.geometry import interpolate_poses
from core.trajectory_io import read_kitti_poses, read_tum
from ingest.errors import IngestError

__all__ = ["R_BODY_OPTICAL", "associate_poses", "body_to_optical", "poses_from_file"]

#: Columns are the optical x (right), y (down), z (forward) axes in body axes (x fwd, y left, z up).
R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def body_to_optical(poses: np.ndarray) -> np.ndarray:
    """``T_world_optical = T_world_body @ [[R_BODY_OPTICAL, 0], [0, 1]]`` for (..., 4, 4) poses."""
    M = np.eye(4)
    M[:3, :3] = R_BODY_OPTICAL
    return np.asarray(poses, dtype=np.float64) @ M


def associate_poses(
    frame_stamps_ns, pose_times_ns, poses, max_gap_ns: int
) -> tuple[np.ndarray, dict]:
    """Poses (N, 4, 4) at the frame stamps, NaN where a frame gets none, and a report.

    A frame at the same time as a pose sample gets that sample exactly. Otherwise it gets the
    interpolation (linear translation, slerp rotation) of its two bracketing samples when it lies
    inside ``[first pose time, last pose time]`` and those samples are at most ``max_gap_ns``
    apart. Pose samples are sorted by time; of several samples at one time the first is kept.

    Report keys (counts of frames): ``exact``, ``interpolated`` (strictly between samples),
    ``outside_range``, ``gap_too_large``, plus ``frames`` (N) and ``with_pose``
    (``exact + interpolated``).
    """
    stamps = np.asarray(frame_stamps_ns, dtype=np.int64).reshape(-1)
    times = np.asarray(pose_times_ns, dtype=np.int64).reshape(-1)
    P = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    if times.shape[0] != P.shape[0]:
        raise IngestError(f"associate_poses: {times.shape[0]} pose times but {P.shape[0]} poses")
    out = np.full((stamps.shape[0], 4, 4), np.nan)
    report = {
        "frames": int(stamps.shape[0]),
        "exact": 0,
        "interpolated": 0,
        "outside_range": 0,
        "gap_too_large": 0,
    }
    if times.shape[0] == 0:
        report["outside_range"] = int(stamps.shape[0])
        report["with_pose"] = 0
        return out, report
    order = np.argsort(times, kind="stable")
    times, P = times[order], P[order]
    keep = np.concatenate([[True], np.diff(times) > 0])
    times, P = times[keep], P[keep]

    j = np.searchsorted(times, stamps, side="left")  # times[j-1] < s <= times[j]
    jc = np.minimum(j, times.shape[0] - 1)
    exact = times[jc] == stamps
    outside = ~exact & ((stamps < times[0]) | (stamps > times[-1]))
    inner = ~exact & ~outside
    gap = np.zeros(stamps.shape[0], dtype=np.int64)
    gap[inner] = times[j[inner]] - times[j[inner] - 1]
    too_large = inner & (gap > max_gap_ns)
    interp = inner & ~too_large
    out[exact] = P[jc[exact]]
    if interp.any():
        # Relative times keep full ns precision in float64 (int64 ns since 1970 would not).
        t0 = times[0]
        out[interp] = interpolate_poses(
            (times - t0).astype(np.float64), P, (stamps[interp] - t0).astype(np.float64)
        )
    report.update(
        exact=int(exact.sum()),
        interpolated=int(interp.sum()),
        outside_range=int(outside.sum()),
        gap_too_large=int(too_large.sum()),
        with_pose=int(exact.sum() + interp.sum()),
    )
    return out, report


def _tum_times_ns(path) -> np.ndarray:
    """The TUM timestamp column as exact integer ns (float64 seconds since 1970 only resolve
    ~0.2 us, which would break exact matches with frame stamps). Same line rules as read_tum."""
    out = []
    with open(path) as f:
        for line in f:
            text = line.split("#", 1)[0].strip()
            if text:
                out.append(
                    int(
                        (
                            Decimal(text.replace(",", " ").split()[0]) * 1_000_000_000
                        ).to_integral_value()
                    )
                )
    return np.array(out, dtype=np.int64)


def poses_from_file(
    path: str | os.PathLike,
    frame_stamps_ns,
    fmt: str = "tum",
    max_gap_ns: int = 200_000_000,
    frame_ids=None,
) -> tuple[np.ndarray, dict]:
    """Poses for the frames from a trajectory file: ``(poses (N, 4, 4) NaN where none, report)``.

    ``fmt="tum"``: ``timestamp(s) tx ty tz qx qy qz qw`` lines, matched by time (seconds -> ns)
    through :func:`associate_poses` with ``max_gap_ns``. ``fmt="kitti"``: one 3x4 row-major pose
    per camera frame, in frame order; the line count must equal the frame count. ``frame_ids``
    (N,): the frames' numbers in the log when a salvage left some out; line ``frame_ids[i]``
    is then frame i's pose, and the file must have a line for the last frame at least.
    """
    stamps = np.asarray(frame_stamps_ns, dtype=np.int64).reshape(-1)
    ids = np.arange(len(stamps)) if frame_ids is None else np.asarray(frame_ids, np.int64)
    gaps = len(ids) > 0 and int(ids[-1]) != len(ids) - 1
    if fmt == "tum":
        _, P = read_tum(path)
        return associate_poses(stamps, _tum_times_ns(path), P, max_gap_ns)
    if fmt == "kitti":
        P = read_kitti_poses(path)
        if gaps and P.shape[0] > ids[-1]:
            P = P[ids]
        if P.shape[0] != stamps.shape[0]:
            raise IngestError(
                f"{os.fspath(path)}: KITTI pose file has {P.shape[0]} poses but the camera log has {stamps.shape[0]} frames; "
                "a KITTI file needs exactly one line per camera frame (use a TUM file with timestamps otherwise)"
            )
        n = int(stamps.shape[0])
        return P.astype(np.float64), {
            "frames": n,
            "exact": n,
            "interpolated": 0,
            "outside_range": 0,
            "gap_too_large": 0,
            "with_pose": n,
        }
    raise IngestError(f"poses_from_file: fmt must be 'tum' or 'kitti', got {fmt!r}")
