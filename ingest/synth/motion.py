"""Camera trajectories for the synthetic world: a car-like generator and KITTI pose files.

All poses are camera-to-world (T_w_cam) 4x4 float64 matrices in the KITTI camera convention:
x right, y down, z forward, metres. The world frame is the first camera frame, so every returned
trajectory starts at the identity. The car moves in the world x-z plane (y = 0 for generated
motion); yaw is a rotation about +y (down), so a positive yaw rate turns the car to the right.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.trajectory_io import read_kitti_poses
from ingest.errors import IngestError
from ingest.synth.terrain import Terrain

MAX_SPEED = 15.0  # m/s (54 km/h, urban KITTI driving)
MAX_ACCEL = 2.0  # m/s^2 when speeding up
MAX_DECEL = 3.0  # m/s^2 when braking
MAX_JERK = 1.5  # m/s^3: acceleration itself changes smoothly
MAX_LAT_ACCEL = 2.5  # m/s^2: curves tighten only at low speed
MIN_RADIUS = 12.0  # m: tightest turn (a junction)
MAX_CURVATURE_RATE = 0.03  # 1/(m s): clothoid-like entry into curves
PITCH_PER_ACCEL = 0.004  # rad per m/s^2: the nose dips when braking
ROLL_PER_LAT_ACCEL = 0.003  # rad per m/s^2: the body leans out of a curve
SUBSTEPS = 10  # integration steps per frame


def _segments(rng: np.random.Generator, duration_s: float, span: tuple[float, float]):
    """Random switch times covering [0, duration_s]: the car changes its mind every few seconds."""
    times = [0.0]
    while times[-1] < duration_s:
        times.append(times[-1] + rng.uniform(*span))
    return np.array(times)


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class DriveStyle:
    """How a generated car drives: the defaults are the original world's (0-15 m/s)."""

    max_speed: float = MAX_SPEED  # m/s
    stop_probability: float = 0.12  # share of speed segments whose target is a full stop
    stop_s: float | None = None  # s of standstill per stop (0.5-1.5x); None: a segment's length
    min_radius_m: float = MIN_RADIUS  # m: the tightest turn
    start_at_rest: bool = False  # the drive begins with a stop (standing, then pulling away)
    # Slow down to the speed a tight turn allows (sqrt(MAX_LAT_ACCEL * min_radius_m), 4-6 m/s)
    # while it lasts, as a driver does at a junction. Without it a tight turn came only when the
    # speed target happened to be low: 16 s training drives turned at most 2.5 degrees a frame,
    # while an 80 s log held a 3.2 degrees a frame hairpin no model had seen.
    slow_for_turns: bool = False


def generate_motion(
    num_frames: int, seed: int, rate_hz: float = 10.0, style: DriveStyle | None = None
) -> np.ndarray:
    """A car-like camera trajectory: (num_frames, 4, 4) camera-to-world poses, first = identity.

    Speed follows random targets in [0, max_speed] m/s (including stops) with bounded
    acceleration and jerk; curvature follows random targets (straights, gentle bends, tight turns)
    with a bounded rate of change and a lateral-acceleration limit, so the yaw rate stays below
    ~0.46 rad/s (the default style) to ~0.6 rad/s (a 7 m radius). Pitch and roll are small
    (< 1 degree) and come from the accelerations, as a car body's do. Flat ground (y = 0).
    Frames are ``1 / rate_hz`` seconds apart.
    """
    x, z, yaw, pitch, roll = _integrate(num_frames, seed, rate_hz, style or DriveStyle())
    out = np.empty((num_frames, 4, 4))
    for i in range(num_frames):
        T = np.eye(4)
        T[:3, :3] = _rot_y(yaw[i]) @ _rot_x(pitch[i]) @ _rot_z(roll[i])
        T[:3, 3] = (x[i], 0.0, z[i])
        out[i] = T
    return out


def drive(
    num_frames: int,
    seed: int,
    rate_hz: float,
    style: DriveStyle,
    terrain: Terrain,
    height_m: float,
    pitch_deg: float = 0.0,
    roll_deg: float = 0.0,
) -> np.ndarray:
    """Camera-to-world poses of a camera on a car driving over ``terrain`` (gravity frame).

    The camera sits ``height_m`` vertically above the ground under it; the car body follows the
    ground's grade (pitch) and cross slope (roll) plus the small body motions of
    :func:`generate_motion`; the camera is mounted on it pitched down by ``pitch_deg`` and rolled
    by ``roll_deg`` (clockwise seen from behind). The world frame is gravity aligned (y down),
    not the first camera frame: :func:`rebase` gives poses that start at the identity.
    """
    x, z, yaw, pitch, roll = _integrate(num_frames, seed, rate_hz, style)
    gx, gz = terrain.slope(x, z)
    s, c = np.sin(yaw), np.cos(yaw)
    grade = -(gx * s + gz * c)  # rise per metre along the heading (y is down)
    cross = -(gx * c - gz * s)  # rise per metre to the right
    y = terrain.height(x, z) - height_m
    mount = _rot_x(-np.radians(pitch_deg)) @ _rot_z(np.radians(roll_deg))
    out = np.empty((num_frames, 4, 4))
    for i in range(num_frames):
        T = np.eye(4)
        body = _rot_y(yaw[i]) @ _rot_x(pitch[i] + np.arctan(grade[i]))
        T[:3, :3] = body @ _rot_z(roll[i] - np.arctan(cross[i])) @ mount
        T[:3, 3] = (x[i], y[i], z[i])
        out[i] = T
    return out


def _speed_plan(rng, duration, style: DriveStyle):
    """Switch times and target speeds (m/s) of the speed controller."""
    speed_t = _segments(rng, duration, (4.0, 12.0))
    speed_target = np.where(
        rng.uniform(size=len(speed_t)) < style.stop_probability,
        0.0,
        rng.uniform(2.0, style.max_speed, len(speed_t)),
    )
    speed_target[0] = rng.uniform(4.0, min(12.0, style.max_speed))  # start rolling
    if style.start_at_rest:  # drawn above all the same: the rest of the plan keeps its draws
        speed_target[0] = 0.0
    return speed_t, speed_target


def _long_stops(rng, speed_t, speed_target, style: DriveStyle, duration):
    """Stretch each stop segment to braking time + ``stop_s`` (0.5-1.5x) of standstill."""
    span = np.diff(np.r_[speed_t, max(speed_t[-1], duration)])
    hold = rng.uniform(0.5, 1.5, len(span)) * style.stop_s
    before = np.r_[speed_target[0], speed_target[:-1]]
    stop = speed_target == 0.0
    span[stop] = before[stop] / 1.5 + 2.0 + hold[stop]  # braking from the previous target
    t = np.r_[0.0, np.cumsum(span)[:-1]]
    # Longer stops: cover the drive with the last target. The last span is 0 when the segments
    # end exactly at the drive's end (seed 1093 of 200 frames): step 1 s then, not forever.
    step = span[-1] if span[-1] > 0 else 1.0
    while t[-1] < duration:
        t, speed_target = np.r_[t, t[-1] + step], np.r_[speed_target, speed_target[-1]]
    return t, speed_target


def _integrate(num_frames, seed, rate_hz, style: DriveStyle):
    """Per frame: x, z (m), yaw, body pitch, body roll (rad) of the generated drive."""
    if num_frames < 1:
        raise IngestError(f"generate_motion: num_frames must be >= 1, got {num_frames}")
    if not rate_hz > 0:
        raise IngestError(f"generate_motion: rate_hz must be positive, got {rate_hz}")
    rng = np.random.default_rng([int(seed), 0x6D6F74])  # 'mot': a stream of its own
    dt = 1.0 / (rate_hz * SUBSTEPS)
    n = (num_frames - 1) * SUBSTEPS + 1
    duration = n * dt
    max_speed, min_radius = float(style.max_speed), float(style.min_radius_m)

    speed_t, speed_target = _speed_plan(rng, duration, style)
    curve_t = _segments(rng, duration, (2.0, 8.0))
    kinds = rng.uniform(size=len(curve_t))
    signs = rng.choice([-1.0, 1.0], len(curve_t))
    curve_target = np.where(
        kinds < 0.45,
        0.0,
        np.where(kinds < 0.85, rng.uniform(1 / 300, 1 / 60, len(curve_t)), 1 / min_radius),
    )
    curve_target *= signs
    if style.stop_s is not None:
        speed_t, speed_target = _long_stops(rng, speed_t, speed_target, style, duration)

    times = np.arange(n) * dt
    v_goal = speed_target[np.searchsorted(speed_t, times, side="right") - 1]
    k_goal = curve_target[np.searchsorted(curve_t, times, side="right") - 1]
    if style.slow_for_turns:
        tight = np.abs(k_goal) >= 1.0 / min_radius
        v_goal = np.where(tight, np.minimum(v_goal, np.sqrt(MAX_LAT_ACCEL * min_radius)), v_goal)

    v = float(speed_target[0])
    a = kappa = yaw = x = z = 0.0
    out = np.empty((5, num_frames))
    for k in range(n):
        if k % SUBSTEPS == 0:
            a_lat = v * v * kappa
            out[:, k // SUBSTEPS] = (x, z, yaw, PITCH_PER_ACCEL * a, -ROLL_PER_LAT_ACCEL * a_lat)
        vt = v_goal[k]
        # The extra -0.3 m/s^2 when stopping makes the car actually reach 0 (not asymptotically).
        a_cmd = min(max(0.5 * (vt - v) - (0.3 if vt == 0.0 else 0.0), -MAX_DECEL), MAX_ACCEL)
        a += min(max(a_cmd - a, -MAX_JERK * dt), MAX_JERK * dt)
        if v <= 0.0 and a < 0.0:
            a = 0.0  # a stopped car does not roll backwards
        v = min(max(v + a * dt, 0.0), max_speed)
        k_lim = min(1.0 / min_radius, MAX_LAT_ACCEL / max(v * v, 1e-6))
        kt = min(max(k_goal[k], -k_lim), k_lim)
        step = MAX_CURVATURE_RATE * dt
        kappa = min(max(kappa + min(max(kt - kappa, -step), step), -k_lim), k_lim)
        yaw_mid = yaw + 0.5 * v * kappa * dt  # midpoint rule keeps arcs round
        x += v * dt * np.sin(yaw_mid)
        z += v * dt * np.cos(yaw_mid)
        yaw += v * kappa * dt
    return out


def rebase(poses: np.ndarray) -> np.ndarray:
    """Express poses relative to the first one, so the trajectory starts at the identity."""
    poses = np.asarray(poses, dtype=np.float64)
    return np.linalg.inv(poses[0])[None] @ poses


def load_pose_file(
    path: str | Path, num_frames: int | None = None, start: int = 0, stride: int = 1
) -> np.ndarray:
    """Frames ``start, start + stride, ...`` of a KITTI pose file, re-based to start at identity.

    ``num_frames=None`` takes every frame from ``start`` to the end at the given stride. Raises
    :class:`IngestError` naming the file when it holds too few poses.
    """
    if start < 0 or stride < 1:
        raise IngestError(f"{path}: start must be >= 0 and stride >= 1 (got {start}, {stride})")
    poses = read_kitti_poses(path)
    available = len(range(start, len(poses), stride))
    if num_frames is None:
        num_frames = available
    if num_frames < 1 or available < num_frames:
        raise IngestError(
            f"{path}: holds {len(poses)} poses; {num_frames} frames from {start} with stride "
            f"{stride} need {start + (max(num_frames, 1) - 1) * stride + 1}"
        )
    return rebase(poses[start : start + num_frames * stride : stride])
