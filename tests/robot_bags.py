"""Robot recordings as ``ros2 bag record`` leaves them, for the ingest's rosbag tests.

:func:`write_robot_bag` writes a rosbag2 folder ``OUT/NAME/``: ``metadata.yaml`` (format version
5, as ROS 2 Humble writes it) and ``NAME_0.mcap``, ``NAME_1.mcap``, ... split in time, as the
``rosbag2_storage_mcap`` plugin writes them (profile ``ros2``, ``ros2msg`` schemas holding the
full concatenated definition, CDR messages, channel metadata ``offered_qos_profiles``, every
topic's channel in every split, ``/tf_static`` in the first split only). A ground vehicle drives
on the odom plane (REP 103: x forward, y left, z up) with a camera on a fixed mount:

- ``/tf_static``: base_link -> camera_link (1.2 m ahead, 0.5 m up, pitched 8 degrees down) and
  camera_link -> camera_optical_frame (the REP 103 optical rotation);
- ``/tf`` (odom -> base_link) and ``/odom`` (``nav_msgs/msg/Odometry``) at 50 Hz, 3 ms off the
  image stamps;
- ``/camera/image_raw/compressed`` and ``/camera/camera_info``, one each per image.

The motion is analytic (:class:`Motion`), so every pose is exact at any time. Frames are the
synthetic world (:mod:`ingest.synth`) seen from the true optical pose at each image stamp,
through the lens in the CameraInfo (distortion applied by resampling a wider supersampled
pinhole render); :attr:`RobotBag.pinhole_frames` are the same views through the ideal pinhole
camera with the same K.

:func:`to_ros1_bag` and :func:`to_sqlite3` convert a folder with ``rosbags-convert``;
:func:`drop_metadata`, :func:`drop_split` and :func:`corrupt_split` damage one for the
bad-input tests, as do ``write_robot_bag(..., broken_tf=True)`` and an unknown distortion model.
"""

from __future__ import annotations

import functools
import json
import shutil
import struct
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from mcap.writer import CompressionType, IndexType
from mcap.writer import Writer as McapWriter
from scipy.spatial.transform import Rotation

__all__ = [
    "CAMERA_TOPIC",
    "INFO_TOPIC",
    "Motion",
    "RobotBag",
    "bag_index",
    "corrupt_split",
    "drop_metadata",
    "drop_split",
    "msgdef",
    "to_ros1_bag",
    "to_sqlite3",
    "write_robot_bag",
]

CAMERA_TOPIC = "/camera/image_raw/compressed"
INFO_TOPIC = "/camera/camera_info"
TF_TOPIC = "/tf"
TF_STATIC_TOPIC = "/tf_static"
ODOM_TOPIC = "/odom"
ODOM_FRAME, BASE_FRAME = "odom", "base_link"
CAMERA_LINK, OPTICAL_FRAME = "camera_link", "camera_optical_frame"
BROKEN_PARENT = "base_footprint"  # broken_tf: camera_link hangs off this, which nothing links

RECORD_START_NS = 1_700_000_000_000_000_000 + 123_456_789  # when "ros2 bag record" started
FIRST_IMAGE_NS = 40_000_000  # after the start
TF_RATE_HZ = 50.0
TF_OFFSET_NS = 3_000_000  # /tf and /odom stamps sit 3 ms off the image stamps
CHUNK_SIZE = 768 * 1024  # libmcap's default chunk size, which rosbag2_storage_mcap keeps
MOUNT_XYZ = (1.2, 0.0, 0.5)  # camera_link in base_link, m
MOUNT_PITCH_DEG = 8.0  # camera pitched down: + about camera_link's y (left) axis
SUPERSAMPLE = 2  # rendered pixels per output pixel and axis (then area-averaged)

_TOPIC_TYPES = {  # in the order the recorder discovers them
    TF_STATIC_TOPIC: "tf2_msgs/msg/TFMessage",
    TF_TOPIC: "tf2_msgs/msg/TFMessage",
    ODOM_TOPIC: "nav_msgs/msg/Odometry",
    INFO_TOPIC: "sensor_msgs/msg/CameraInfo",
    CAMERA_TOPIC: "sensor_msgs/msg/CompressedImage",
}

# -- message definitions, as rosbag2's LocalMessageDefinitionSource concatenates them ---------

# The fields of each .msg file (comments left out); relative type names as the files have them.
_MSG_FILES = {
    "builtin_interfaces/Time": "int32 sec\nuint32 nanosec\n",
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id\n",
    "sensor_msgs/CompressedImage": "std_msgs/Header header\nstring format\nuint8[] data\n",
    "sensor_msgs/CameraInfo": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\n"
        "float64[] d\nfloat64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\n"
        "uint32 binning_y\nRegionOfInterest roi\n"
    ),
    "sensor_msgs/RegionOfInterest": (
        "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n"
    ),
    "tf2_msgs/TFMessage": "geometry_msgs/TransformStamped[] transforms\n",
    "geometry_msgs/TransformStamped": (
        "std_msgs/Header header\nstring child_frame_id\nTransform transform\n"
    ),
    "geometry_msgs/Transform": "Vector3 translation\nQuaternion rotation\n",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Pose": "Point position\nQuaternion orientation\n",
    "geometry_msgs/PoseWithCovariance": "Pose pose\nfloat64[36] covariance\n",
    "geometry_msgs/Twist": "Vector3 linear\nVector3 angular\n",
    "geometry_msgs/TwistWithCovariance": "Twist twist\nfloat64[36] covariance\n",
    "nav_msgs/Odometry": (
        "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\n"
        "geometry_msgs/TwistWithCovariance twist\n"
    ),
}
_PRIMITIVES = {"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
               "int32", "uint32", "int64", "uint64", "string"}  # fmt: skip


def _dependencies(name: str) -> list[str]:
    """The field types of a .msg file, made absolute, sorted (rosbag2 keeps a std::set)."""
    package = name.split("/")[0]
    deps = set()
    for line in _MSG_FILES[name].splitlines():
        base = line.split()[0].split("[")[0]
        if base not in _PRIMITIVES:
            deps.add(base if "/" in base else f"{package}/{base}")
    return sorted(deps)


def msgdef(type_name: str) -> str:
    """The schema text ros2 bag stores for ``type_name`` ("pkg/msg/Type"): the type's .msg
    file, then each dependency once, depth first in sorted order, after a newline, a line of 80
    ``=`` and ``MSG: pkg/Type``."""
    seen: set[str] = set()

    def text(name: str) -> str:
        out = _MSG_FILES[name]
        for dep in _dependencies(name):
            if dep not in seen:
                seen.add(dep)
                out += "\n" + "=" * 80 + f"\nMSG: {dep}\n" + text(dep)
        return out

    package, _, short = type_name.split("/")
    return text(f"{package}/{short}")


# -- QoS as Humble records it (metadata.yaml and the channel metadata) --------------------------

_INFINITE = "\n    sec: 9223372036\n    nsec: 854775807"


def _qos(reliability: int, durability: int) -> str:
    """One offered QoS profile in Humble's YAML text (rmw enums: reliability 1 reliable,
    2 best effort; durability 1 transient local, 2 volatile; history 3 unknown)."""
    return (
        f"- history: 3\n  depth: 0\n  reliability: {reliability}\n  durability: {durability}\n"
        f"  deadline:{_INFINITE}\n  lifespan:{_INFINITE}\n  liveliness: 1\n"
        f"  liveliness_lease_duration:{_INFINITE}\n  avoid_ros_namespace_conventions: false"
    )


_QOS = {
    TF_STATIC_TOPIC: _qos(1, 1),  # latched
    TF_TOPIC: _qos(1, 2),
    ODOM_TOPIC: _qos(1, 2),
    INFO_TOPIC: _qos(2, 2),  # camera drivers publish with the sensor-data profile
    CAMERA_TOPIC: _qos(2, 2),
}

# -- geometry ----------------------------------------------------------------------------------


def _rigid(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


# Optical axes in the body frame: x right = -y, y down = -z, z forward = x (REP 103).
R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
T_BASE_CAMLINK = _rigid(_rot_y(np.radians(MOUNT_PITCH_DEG)), MOUNT_XYZ)
T_CAMLINK_OPTICAL = _rigid(R_BODY_OPTICAL, (0.0, 0.0, 0.0))
T_BASE_OPTICAL = T_BASE_CAMLINK @ T_CAMLINK_OPTICAL
# The renderer's world: x right, y down (gravity), z forward, ground at y = camera y + the
# world's camera height. Its axes from odom's: the same permutation as body -> optical.
T_RENDER_ODOM = _rigid(R_BODY_OPTICAL.T, (0.0, 0.0, 0.0))


@dataclass(frozen=True)
class Motion:
    """odom -> base_link of a car on the odom plane, exact at any time: ``speed`` m/s forward,
    turning left at ``yaw_rate`` rad/s from ``turn_start_s`` to ``turn_end_s`` after ``t0_ns``
    (straight before and after), starting at the odom origin facing +x."""

    t0_ns: int
    speed: float
    yaw_rate: float
    turn_start_s: float
    turn_end_s: float

    def _yaw(self, t: np.ndarray) -> np.ndarray:
        return self.yaw_rate * (np.clip(t, self.turn_start_s, self.turn_end_s) - self.turn_start_s)

    def _xy(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        v, w, ta, tb = self.speed, self.yaw_rate, self.turn_start_s, self.turn_end_s
        x, y = v * np.minimum(t, ta), np.zeros_like(t)  # straight up to the turn
        psi = self._yaw(t)
        if w != 0.0:  # the arc
            x = x + (v / w) * np.sin(psi)
            y = y + (v / w) * (1.0 - np.cos(psi))
        else:
            x = x + v * (np.clip(t, ta, tb) - ta)
        after = np.maximum(t - tb, 0.0)  # straight again
        psi_b = self.yaw_rate * (tb - ta)
        return x + v * np.cos(psi_b) * after, y + v * np.sin(psi_b) * after

    def seconds(self, stamps_ns) -> np.ndarray:
        return (np.asarray(stamps_ns, np.int64) - self.t0_ns) / 1e9

    def base_poses(self, stamps_ns) -> np.ndarray:
        """(N, 4, 4) T_odom_base at ``stamps_ns``."""
        t = self.seconds(stamps_ns)
        x, y = self._xy(t)
        psi = self._yaw(t)
        T = np.zeros((len(t), 4, 4))
        c, s = np.cos(psi), np.sin(psi)
        T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
        T[:, 2, 2] = T[:, 3, 3] = 1.0
        T[:, 0, 3], T[:, 1, 3] = x, y
        return T

    def yaw_rates(self, stamps_ns) -> np.ndarray:
        t = self.seconds(stamps_ns)
        return np.where((t >= self.turn_start_s) & (t < self.turn_end_s), self.yaw_rate, 0.0)


# -- lenses ------------------------------------------------------------------------------------

_OPENCV_MODELS = {"plumb_bob": 5, "rational_polynomial": 8}
_FISHEYE_MODELS = {"equidistant": 4, "kannala_brandt": 4}  # kannala_brandt: ROS has no such name


def _distort(model: str, k, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalised undistorted (x, y) -> normalised distorted coordinates."""
    if model in _FISHEYE_MODELS:
        r = np.hypot(x, y)
        th = np.arctan(r)
        th2 = th * th
        thd = th * (1 + th2 * (k[0] + th2 * (k[1] + th2 * (k[2] + th2 * k[3]))))
        scale = np.where(r > 1e-12, thd / np.maximum(r, 1e-300), 1.0)
        return x * scale, y * scale
    k1, k2, p1, p2, k3, k4, k5, k6 = (list(k) + [0.0] * 8)[:8]
    r2 = x * x + y * y
    radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return xd, yd


def _undistort(model: str, k, K: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, float]:
    """((N, 2) normalised undistorted coordinates of distorted pixels ``uv``, the worst
    reprojection error in pixels). OpenCV's estimate, then Newton steps on the forward model."""
    pts = np.ascontiguousarray(uv, np.float64).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    D = np.asarray(k, np.float64)
    if model in _FISHEYE_MODELS:
        xy = cv2.fisheye.undistortPoints(pts, K, D, criteria=crit).reshape(-1, 2)
    else:
        xy = cv2.undistortPoints(pts, K, D, criteria=crit).reshape(-1, 2)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    tx, ty = (uv[:, 0] - cx) / fx, (uv[:, 1] - cy) / fy
    x, y = xy[:, 0].copy(), xy[:, 1].copy()
    h = 1e-7
    for _ in range(30):
        xd, yd = _distort(model, k, x, y)
        rx, ry = xd - tx, yd - ty
        if max(np.abs(rx).max() * fx, np.abs(ry).max() * fy) < 1e-10:
            break
        ax, ay = _distort(model, k, x + h, y)
        bx, by = _distort(model, k, x, y + h)
        a, c = (ax - xd) / h, (ay - yd) / h  # d(xd, yd)/dx
        b, d = (bx - xd) / h, (by - yd) / h  # d(xd, yd)/dy
        det = a * d - b * c
        x, y = x - (d * rx - b * ry) / det, y - (a * ry - c * rx) / det
    xd, yd = _distort(model, k, x, y)
    err = float(max(np.abs(xd - tx).max() * fx, np.abs(yd - ty).max() * fy))
    return np.stack([x, y], axis=1), err


def _check_lens(distortion) -> tuple[str, tuple[float, ...]]:
    if distortion is None:
        return "plumb_bob", (0.0,) * 5
    model, coeffs = distortion
    coeffs = tuple(float(c) for c in coeffs)
    need = {**_OPENCV_MODELS, **_FISHEYE_MODELS}.get(model)
    if need is None:
        raise ValueError(
            f"write_robot_bag: cannot render distortion model {model!r}; known: "
            f"{sorted({**_OPENCV_MODELS, **_FISHEYE_MODELS})}"
        )
    if len(coeffs) != need:
        raise ValueError(f"write_robot_bag: {model} takes {need} coefficients, got {len(coeffs)}")
    return model, coeffs


# -- rendering ---------------------------------------------------------------------------------


class _Views:
    """Renders the world around the camera path through a pinhole K, supersampled."""

    def __init__(self, cams_render: np.ndarray, seed: int, world: str, duration_s: float):
        from ingest.synth.randomise import draw_look
        from ingest.synth.world import World

        look = None if world == "classic" else draw_look(seed, world)
        self.world = World.build(cams_render, seed, look, None, duration_s)

    def render(self, poses, times_s, K: tuple, size: tuple[int, int]) -> list[np.ndarray]:
        """(H, W, 3) float32 frames through pinhole ``K`` at ``size`` (W, H)."""
        from ingest.synth.render import Renderer
        from ingest.synth.sensor import Sensor

        # No noise, no vignetting: both belong to the sensor behind the lens, not the view.
        r = Renderer(self.world, size[0], size[1], K, Sensor(noise=0.0, vignette=0.0))
        return [
            r.render(p, time_s=t).astype(np.float32) for p, t in zip(poses, times_s, strict=True)
        ]


def _shrink(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    if img.shape[1] != size[0]:
        img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


def _render(views: _Views, poses, times_s, K, size, model, coeffs, ss: int = SUPERSAMPLE):
    """(distorted frames, pinhole frames), each (N, H, W, 3) uint8, and the worst
    undistortion error in pixels."""
    fx, fy, cx, cy = K
    W, H = size
    Ks = (ss * fx, ss * fy, ss * (cx + 0.5) - 0.5, ss * (cy + 0.5) - 0.5)
    pinhole = np.stack(
        [_shrink(f, size) for f in views.render(poses, times_s, Ks, (ss * W, ss * H))]
    )
    if not any(coeffs):
        return pinhole.copy(), pinhole, 0.0
    # Output subpixel centres in distorted pixel coordinates, then the ray of each.
    us, vs = (np.arange(ss * W) + 0.5) / ss - 0.5, (np.arange(ss * H) + 0.5) / ss - 0.5
    uu, vv = np.meshgrid(us, vs)
    Km = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    xy, err = _undistort(model, coeffs, Km, np.stack([uu.ravel(), vv.ravel()], 1))
    if err > 1e-6:
        raise ValueError(f"write_robot_bag: undistortion off by {err:.2g} px: lens too strong")
    # A wide pinhole render with the same angular density at the centre, covering every ray.
    margin = 3.0
    lo, hi = xy.min(0), xy.max(0)
    fxw, fyw = ss * fx, ss * fy
    cxw, cyw = margin - lo[0] * fxw, margin - lo[1] * fyw
    Ww = int(np.ceil((hi[0] - lo[0]) * fxw + 2 * margin)) + 1
    Hw = int(np.ceil((hi[1] - lo[1]) * fyw + 2 * margin)) + 1
    if Ww * Hw > 40 * (ss * W) * (ss * H):
        raise ValueError(f"write_robot_bag: the lens {model} {coeffs} sees too wide to render")
    map_x = (xy[:, 0] * fxw + cxw).reshape(ss * H, ss * W).astype(np.float32)
    map_y = (xy[:, 1] * fyw + cyw).reshape(ss * H, ss * W).astype(np.float32)
    wide = views.render(poses, times_s, (fxw, fyw, cxw, cyw), (Ww, Hw))
    frames = [
        _shrink(cv2.remap(w, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE), size)
        for w in wide
    ]
    return np.stack(frames), pinhole, err


def _motion(stamps: np.ndarray, rate_hz: float, yaw_rate: float) -> Motion:
    """~1.5 m per image at any rate; the turn from 30 % to 80 % of the drive, its start and end
    on /tf samples (a yaw-rate kink between two samples would be the one thing linear + slerp
    interpolation of /tf cannot follow, ~1e-4 m; the ingest's 1e-4 check would then measure
    the recording, not the reader)."""
    span_s = (stamps[-1] - RECORD_START_NS) / 1e9
    period, offset = 1.0 / TF_RATE_HZ, TF_OFFSET_NS / 1e9

    def on_grid(s: float) -> float:
        return offset + round((s - offset) / period) * period

    return Motion(
        RECORD_START_NS, 1.5 * rate_hz, yaw_rate, on_grid(0.3 * span_s), on_grid(0.8 * span_s)
    )


@functools.lru_cache(maxsize=4)
def _frames(frames, rate_hz, yaw_rate, size, K, model, coeffs, seed, world, supersample):
    """(distorted, pinhole, undistortion error) of a drive, read-only: bags that differ only in
    what is written around the frames (splits, format, TF, ...) render once."""
    stamps, _ = _stamps(frames, rate_hz)
    motion = _motion(stamps, rate_hz, yaw_rate)
    cams = T_RENDER_ODOM @ motion.base_poses(stamps) @ T_BASE_OPTICAL
    times_s = motion.seconds(stamps)
    views = _Views(cams, seed, world, float(times_s[-1]) + 1.0)
    distorted, pinhole, err = _render(views, cams, times_s, K, size, model, coeffs, supersample)
    distorted.flags.writeable = pinhole.flags.writeable = False
    return distorted, pinhole, err


# -- messages ----------------------------------------------------------------------------------


def _stamp(t_ns: int) -> dict:
    return {"sec": int(t_ns) // 1_000_000_000, "nanosec": int(t_ns) % 1_000_000_000}


def _header(t_ns: int, frame: str) -> dict:
    return {"stamp": _stamp(t_ns), "frame_id": frame}


def _transform(T: np.ndarray) -> dict:
    q = Rotation.from_matrix(T[:3, :3]).as_quat()  # x y z w
    t = T[:3, 3]
    return {
        "translation": {"x": float(t[0]), "y": float(t[1]), "z": float(t[2])},
        "rotation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])},
    }


def _tf(t_ns: int, parent: str, child: str, T: np.ndarray) -> dict:
    return {"header": _header(t_ns, parent), "child_frame_id": child, "transform": _transform(T)}


def _odometry(t_ns: int, T: np.ndarray, speed: float, yaw_rate: float) -> dict:
    tr = _transform(T)
    pose_cov = np.diag([1e-3, 1e-3, 1e6, 1e6, 1e6, 1e-2]).ravel()  # planar: z, roll, pitch unknown
    twist_cov = np.diag([1e-3, 1e6, 1e6, 1e6, 1e6, 1e-2]).ravel()
    zero = {"x": 0.0, "y": 0.0, "z": 0.0}
    return {
        "header": _header(t_ns, ODOM_FRAME),
        "child_frame_id": BASE_FRAME,
        "pose": {
            "pose": {"position": tr["translation"], "orientation": tr["rotation"]},
            "covariance": pose_cov.tolist(),
        },
        "twist": {
            "twist": {
                "linear": {**zero, "x": float(speed)},
                "angular": {**zero, "z": float(yaw_rate)},
            },
            "covariance": twist_cov.tolist(),
        },
    }


def _camera_info(t_ns: int, size, K, model: str, coeffs) -> dict:
    fx, fy, cx, cy = (float(v) for v in K)
    return {
        "header": _header(t_ns, OPTICAL_FRAME),
        "height": int(size[1]),
        "width": int(size[0]),
        "distortion_model": model,
        "d": [float(c) for c in coeffs],
        "k": [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
        "r": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        "p": [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
        "binning_x": 0,
        "binning_y": 0,
        "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
    }


def _encode(rgb: np.ndarray, image_format: str, jpeg_quality: int) -> bytes:
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if image_format == "jpeg" else []
    ok, buf = cv2.imencode(".jpg" if image_format == "jpeg" else ".png", rgb[..., ::-1], params)
    if not ok:
        raise ValueError(f"write_robot_bag: cv2 could not encode a frame as {image_format}")
    return buf.tobytes()


def _decode(data: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)[..., ::-1].copy()


# -- the bag -----------------------------------------------------------------------------------


@dataclass
class RobotBag:
    """A written recording and the truth behind it. Poses are 4x4 float64; camera poses are
    T_odom_optical (KITTI camera axes: x right, y down, z forward; metres)."""

    path: Path  # the rosbag2 folder
    files: list[Path]  # its splits, in order
    stamps_ns: np.ndarray  # (N,) int64 image stamps (header stamp = log time)
    camera_poses: np.ndarray  # (N, 4, 4) T_odom_optical at the image stamps
    base_poses: np.ndarray  # (N, 4, 4) T_odom_base at the image stamps
    K: tuple[float, float, float, float]  # fx, fy, cx, cy (pixels)
    distortion: str  # the CameraInfo's distortion_model
    coeffs: tuple[float, ...]  # its d
    size: tuple[int, int]  # (width, height)
    frames: np.ndarray  # (N, H, W, 3) uint8 RGB as stored (decoded back from the bag)
    pinhole_frames: np.ndarray  # (N, H, W, 3) uint8 RGB: the same views, ideal pinhole K
    T_base_optical: np.ndarray  # base_link -> camera_optical_frame (what /tf_static gives)
    camera_topic: str = CAMERA_TOPIC
    info_topic: str = INFO_TOPIC
    tf_stamps_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # /tf, /odom
    motion: Motion | None = None  # T_odom_base at any stamp: motion.base_poses(stamps_ns)
    topics: dict[str, str] = field(default_factory=dict)  # topic -> type
    counts: dict[str, int] = field(default_factory=dict)  # topic -> messages
    broken_tf: bool = False
    undistort_error_px: float = 0.0  # worst reprojection error of the lens inversion


def _stamps(frames: int, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """(image stamps, /tf stamps) in ns; /tf from the start until past the last image."""
    period = int(round(1e9 / rate_hz))
    images = RECORD_START_NS + FIRST_IMAGE_NS + period * np.arange(frames, dtype=np.int64)
    tf_period = int(round(1e9 / TF_RATE_HZ))
    n_tf = int((images[-1] - RECORD_START_NS) // tf_period) + 2
    tf = RECORD_START_NS + TF_OFFSET_NS + tf_period * np.arange(n_tf, dtype=np.int64)
    return images, tf


def _messages(bag_stamps, tf_stamps, motion, encoded, K, size, model, coeffs, broken_tf, fmt,
              delay_ns):  # fmt: skip
    """(log time, topic, message dict) in log-time order (ties: publication order); log time
    = header stamp + ``delay_ns``."""
    mount_parent = BROKEN_PARENT if broken_tf else BASE_FRAME
    static = {"transforms": [
        _tf(RECORD_START_NS, mount_parent, CAMERA_LINK, T_BASE_CAMLINK),
        _tf(RECORD_START_NS, CAMERA_LINK, OPTICAL_FRAME, T_CAMLINK_OPTICAL),
    ]}  # fmt: skip
    out = [(RECORD_START_NS, 0, TF_STATIC_TOPIC, static)]
    base = motion.base_poses(tf_stamps)
    rates = motion.yaw_rates(tf_stamps)
    for t, T, w in zip(tf_stamps.tolist(), base, rates, strict=True):
        out.append((t, 1, TF_TOPIC, {"transforms": [_tf(t, ODOM_FRAME, BASE_FRAME, T)]}))
        out.append((t, 2, ODOM_TOPIC, _odometry(t, T, motion.speed, w)))
    for t, data in zip(bag_stamps.tolist(), encoded, strict=True):
        image = {"header": _header(t, OPTICAL_FRAME), "format": fmt, "data": data}
        out.append((t, 3, CAMERA_TOPIC, image))
        out.append((t, 4, INFO_TOPIC, _camera_info(t, size, K, model, coeffs)))
    out.sort(key=lambda m: (m[0], m[1]))
    return [(t + int(delay_ns), topic, msg) for t, _, topic, msg in out]


def _write_split(path: Path, messages, compression: str | None) -> dict[str, int]:
    """One split as rosbag2_storage_mcap writes it; returns the message count per topic."""
    from mcap_ros2._dynamic import serialize_dynamic

    writer = McapWriter(
        str(path),
        chunk_size=CHUNK_SIZE,
        compression={
            None: CompressionType.NONE,
            "zstd": CompressionType.ZSTD,
            "lz4": CompressionType.LZ4,
        }[compression],
        index_types=IndexType.ALL,
        repeat_channels=True,
        repeat_schemas=True,
        use_chunking=True,
        use_statistics=True,
        use_summary_offsets=True,
        enable_crcs=True,  # rosbag2 leaves chunk CRCs out by default; the corrupt tests need them
    )
    writer.start(profile="ros2", library="libmcap (tests/robot_bags.py, rosbag2_storage_mcap)")
    schemas, channels, encoders = {}, {}, {}
    for topic, type_name in _TOPIC_TYPES.items():  # every split holds every topic's channel
        if type_name not in schemas:
            text = msgdef(type_name)
            schemas[type_name] = writer.register_schema(type_name, "ros2msg", text.encode())
            encoders[type_name] = serialize_dynamic(type_name, text)[type_name]
        channels[topic] = writer.register_channel(
            topic, "cdr", schemas[type_name], metadata={"offered_qos_profiles": _QOS[topic]}
        )
    counts = dict.fromkeys(_TOPIC_TYPES, 0)
    for t, topic, msg in messages:
        data = encoders[_TOPIC_TYPES[topic]](msg)
        writer.add_message(channels[topic], log_time=t, data=data, publish_time=t, sequence=0)
        counts[topic] += 1
    writer.finish()
    return counts


def _metadata_yaml(files, messages_per_file, counts_per_file, qos: bool) -> str:
    """metadata.yaml as ROS 2 Humble's rosbag2 writes it (format version 5)."""
    all_t = [t for msgs in messages_per_file for t, _, _ in msgs]
    start, end = min(all_t), max(all_t)
    lines = [
        "rosbag2_bagfile_information:",
        "  version: 5",
        "  storage_identifier: mcap",
        "  duration:",
        f"    nanoseconds: {end - start}",
        "  starting_time:",
        f"    nanoseconds_since_epoch: {start}",
        f"  message_count: {len(all_t)}",
        "  topics_with_message_count:",
    ]
    for topic, type_name in _TOPIC_TYPES.items():
        profile = json.dumps(_QOS[topic]) if qos else "''"
        lines += [
            "    - topic_metadata:",
            f"        name: {topic}",
            f"        type: {type_name}",
            "        serialization_format: cdr",
            f"        offered_qos_profiles: {profile}",
            f"      message_count: {sum(c[topic] for c in counts_per_file)}",
        ]
    lines += ['  compression_format: ""', '  compression_mode: ""', "  relative_file_paths:"]
    lines += [f"    - {f.name}" for f in files]
    lines.append("  files:")
    for f, msgs in zip(files, messages_per_file, strict=True):
        t = [m[0] for m in msgs]
        lines += [
            f"    - path: {f.name}",
            "      starting_time:",
            f"        nanoseconds_since_epoch: {min(t)}",
            "      duration:",
            f"        nanoseconds: {max(t) - min(t)}",
            f"      message_count: {len(t)}",
        ]
    return "\n".join(lines) + "\n"


def _split_by_time(messages, splits: int) -> list[list]:
    """``splits`` consecutive runs of equal time span (ros2 bag --max-bag-duration)."""
    t0, t1 = messages[0][0], messages[-1][0]
    edges = t0 + (t1 - t0 + 1) * np.arange(1, splits) // splits
    parts = [[] for _ in range(splits)]
    for m in messages:
        parts[int(np.searchsorted(edges, m[0], side="right"))].append(m)
    if any(not p for p in parts):
        raise ValueError(f"write_robot_bag: {splits} splits leave one empty; record longer")
    return parts


def write_robot_bag(
    out_dir: str | Path,
    *,
    frames: int = 24,
    size: tuple[int, int] = (160, 96),
    rate_hz: float = 10.0,
    distortion: tuple[str, tuple[float, ...]] | None = ("plumb_bob", (-0.28, 0.07, 0.0, 0.0, 0.0)),
    splits: int = 2,
    image_format: str = "jpeg",
    seed: int = 0,
    name: str = "drive",
    world: str = "classic",
    broken_tf: bool = False,
    K: tuple[float, float, float, float] | None = None,
    yaw_rate: float = 0.3,
    jpeg_quality: int = 90,
    compression: str | None = None,
    qos: bool = True,
    format_string: str | None = None,
    supersample: int = SUPERSAMPLE,
    receive_delay_ns: int = 0,
) -> RobotBag:
    """Record ``frames`` images at ``rate_hz`` into the rosbag2 folder ``out_dir/name/``.

    ``size``: (width, height). ``distortion``: (``distortion_model``, d) of the lens the frames
    are seen through: ``plumb_bob`` (5), ``rational_polynomial`` (8), ``equidistant`` (4), or
    ``kannala_brandt`` (4, rendered as equidistant: a model name ROS does not know); None: an
    ideal pinhole, written as plumb_bob with five zeros. ``K``: (fx, fy, cx, cy); default
    fx = fy = 0.6 width, principal point a little off centre. ``splits``: files, equal in time.
    ``image_format``: "jpeg" or "png" (``format_string`` overrides the CompressedImage format,
    e.g. image_transport's "rgb8; jpeg compressed bgr8"). ``world``: the synthetic world family
    (ingest.synth: "classic", "train", "heldout"). ``broken_tf``: camera_link's parent is
    ``base_footprint``, which nothing links to odom. ``compression``: MCAP chunk compression
    (None as ros2 bag's default, "zstd", "lz4"). ``qos=False`` writes empty QoS profiles.
    ``receive_delay_ns``: each message's log time (when the recorder got it) comes this long
    after its header stamp (0: the same). ``supersample``: rendered pixels per output pixel and axis (1 is fastest). The frames of
    the last few drives are kept in memory: bags that differ only in what is written around
    them (splits, image format, TF, QoS) render once.
    """
    W, H = int(size[0]), int(size[1])
    if frames < 2 or splits < 1:
        raise ValueError(
            f"write_robot_bag: need frames >= 2 and splits >= 1, got {frames}, {splits}"
        )
    if image_format not in ("jpeg", "png"):
        raise ValueError(f"write_robot_bag: image_format must be jpeg or png, got {image_format!r}")
    if world not in ("classic", "train", "heldout"):
        raise ValueError(f"write_robot_bag: world must be classic, train or heldout, got {world!r}")
    model, coeffs = _check_lens(distortion)
    K = tuple(float(v) for v in (K or (0.6 * W, 0.6 * W, 0.51 * W - 0.5, 0.49 * H - 0.5)))

    stamps, tf_stamps = _stamps(frames, rate_hz)
    motion = _motion(stamps, rate_hz, float(yaw_rate))
    base = motion.base_poses(stamps)
    cams = base @ T_BASE_OPTICAL
    distorted, pinhole, err = _frames(
        int(frames), float(rate_hz), float(yaw_rate), (W, H), K, model, coeffs, int(seed), world,
        int(supersample),
    )  # fmt: skip
    encoded = [_encode(f, image_format, jpeg_quality) for f in distorted]
    fmt = format_string or image_format

    folder = Path(out_dir) / name
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    messages = _messages(
        stamps, tf_stamps, motion, encoded, K, (W, H), model, coeffs, broken_tf, fmt,
        receive_delay_ns,
    )  # fmt: skip
    parts = _split_by_time(messages, splits)
    files = [folder / f"{name}_{i}.mcap" for i in range(splits)]
    counts = [_write_split(f, part, compression) for f, part in zip(files, parts, strict=True)]
    (folder / "metadata.yaml").write_text(_metadata_yaml(files, parts, counts, qos))
    return RobotBag(
        path=folder,
        files=files,
        stamps_ns=stamps,
        camera_poses=cams,
        base_poses=base,
        K=K,
        distortion=model,
        coeffs=coeffs,
        size=(W, H),
        frames=np.stack([_decode(b) for b in encoded]),
        pinhole_frames=pinhole.copy(),
        T_base_optical=T_BASE_OPTICAL.copy(),
        tf_stamps_ns=tf_stamps,
        motion=motion,
        topics=dict(_TOPIC_TYPES),
        counts={t: sum(c[t] for c in counts) for t in _TOPIC_TYPES},
        broken_tf=broken_tf,
        undistort_error_px=err,
    )


# -- damaged variants --------------------------------------------------------------------------


def drop_metadata(bag: RobotBag | Path) -> Path:
    """Delete the folder's metadata.yaml (a recording whose recorder was killed)."""
    path = Path(getattr(bag, "path", bag)) / "metadata.yaml"
    path.unlink()
    return path


def _splits(bag: RobotBag | Path) -> list[Path]:
    if isinstance(bag, RobotBag):
        return bag.files
    return sorted(Path(bag).glob("*.mcap"), key=lambda p: int(p.stem.rsplit("_", 1)[1]))


def drop_split(bag: RobotBag | Path, k: int) -> Path:
    """Delete split ``k`` (metadata.yaml still lists it)."""
    path = _splits(bag)[k]
    path.unlink()
    return path


def corrupt_split(bag: RobotBag | Path, k: int, n_bytes: int = 16) -> tuple[Path, int]:
    """Flip ``n_bytes`` in the middle of the largest message of the first chunk of split
    ``k``, so only the chunk's CRC can tell (for an uncompressed chunk; a compressed one gets
    its compressed bytes flipped). Returns (the file, the file offset of the first flipped
    byte)."""
    from mcap.reader import make_reader

    path = _splits(bag)[k]
    with open(path, "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[0]
    raw = bytearray(path.read_bytes())
    pos = chunk.chunk_start_offset + 1 + 8 + 8 + 8 + 8 + 4  # opcode, length, times, size, crc
    (n_comp,) = struct.unpack_from("<I", raw, pos)
    compression = bytes(raw[pos + 4 : pos + 4 + n_comp]).decode()
    pos += 4 + n_comp
    (records_len,) = struct.unpack_from("<Q", raw, pos)
    start, end = pos + 8, pos + 8 + records_len
    if compression:
        target = (start + end) // 2
    else:
        best, p = (0, start), start
        while p < end:
            op, length = raw[p], struct.unpack_from("<Q", raw, p + 1)[0]
            if op == 0x05 and length > best[0]:
                best = (length, p + 9 + 22)  # message data after channel, sequence, 2 times
            p += 9 + length
        target = best[1] + (best[0] - 22) // 2
    for i in range(n_bytes):
        raw[target + i] ^= 0xFF
    path.write_bytes(bytes(raw))
    return path, target


# -- conversions -------------------------------------------------------------------------------


def _convert(args: list[str]) -> None:
    cmd = [sys.executable, "-m", "rosbags.convert", *args]
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({done.returncode}): {done.stderr.strip()}")


def bag_index(path: str | Path) -> list[tuple[str, str, int]]:
    """(topic, message type, log time) of every message in a bag, in time order, read with
    rosbags' AnyReader (a rosbag2 folder or a ROS 1 .bag)."""
    from rosbags.highlevel import AnyReader

    with AnyReader([Path(path)]) as reader:
        return [(c.topic, c.msgtype, t) for c, t, _ in reader.messages()]


def _check_same(src: Path, dst: Path) -> None:
    a = [(topic, t) for topic, _, t in bag_index(src)]
    b = [(topic, t) for topic, _, t in bag_index(dst)]
    if sorted(a) != sorted(b):
        raise RuntimeError(f"conversion of {src} to {dst} changed the messages")


def to_ros1_bag(bag_dir: str | Path, dst_bag_path: str | Path) -> Path:
    """Convert a rosbag2 folder into the ROS 1 bag ``dst_bag_path`` with rosbags-convert, the
    types as ROS 1 Noetic defines them (CameraInfo's D/K/R/P, headers with seq); checks that
    every message arrived."""
    src, dst = Path(bag_dir), Path(dst_bag_path)
    if dst.exists():
        dst.unlink()
    dst.parent.mkdir(parents=True, exist_ok=True)
    _convert(["--src", str(src), "--dst", str(dst), "--dst-typestore", "ros1_noetic"])
    _check_same(src, dst)
    return dst


def to_sqlite3(bag_dir: str | Path, dst_dir: str | Path, version: int = 9) -> Path:
    """Convert a rosbag2 folder into the sqlite3 rosbag2 folder ``dst_dir`` (``NAME.db3`` plus
    metadata.yaml of format ``version``, 8 or 9) with rosbags-convert; checks the messages."""
    src, dst = Path(bag_dir), Path(dst_dir)
    if dst.exists():
        shutil.rmtree(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    _convert(["--src", str(src), "--dst", str(dst), "--dst-storage", "sqlite3",
              "--dst-version", str(version)])  # fmt: skip
    _check_same(src, dst)
    return dst
