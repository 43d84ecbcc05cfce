"""The KITTI odometry folder layout: reader and writer side by side.

Layout (as distributed by cvlibs.net, ``data_odometry_color`` + ``data_odometry_poses``)::

    ROOT/sequences/NN/image_2/000000.png ...   left colour camera, one PNG per frame
    ROOT/sequences/NN/image_0/000000.png ...   left grayscale camera (data_odometry_gray:
                                               1241x376, 8-bit single channel), row "P0:"
    ROOT/sequences/NN/times.txt                one timestamp per frame, seconds from sequence start
    ROOT/sequences/NN/calib.txt                "P0: 12 numbers" ... "P3:", "Tr:" (3x4, row-major)
    ROOT/poses/NN.txt                          KITTI pose file (sequences 00-10 only)
    ROOT/sequences/NN/meta.json                optional: a JSON object describing the sequence
                                               (not KITTI's; the synthetic world's draw)

Poses are camera-to-world 3x4 matrices (KITTI convention: x right, y down, z forward, metres).
Sequences 11-21 ship without poses; they are read with ``poses = None``.

Frames are always decoded to 3 channels: a grayscale frame (``image_0`` / ``image_1``) has its
one channel repeated into R, G and B, since the network takes RGB input.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from core.errors import PoseFileError
from core.trajectory_io import read_kitti_poses, write_kitti_poses
from ingest.errors import IngestError

CAMERAS = ("image_2", "image_3", "image_0", "image_1")


@dataclass(frozen=True)
class KittiSequence:
    """One sequence of a KITTI odometry folder, validated but not yet decoded."""

    name: str
    image_paths: list[Path]
    times_s: np.ndarray  # (N,) float64, seconds from the sequence start
    poses: np.ndarray | None  # (N, 4, 4) camera-to-world, or None for test sequences
    projection: np.ndarray | None  # (3, 4) projection matrix of the chosen camera (pixels);
    # None only when opened with require_calib=False and calib.txt has no row for the camera
    camera: str
    meta: dict = field(default_factory=dict)  # meta.json, if the sequence has one

    def __len__(self) -> int:
        return len(self.image_paths)

    def intrinsics(self) -> tuple[float, float, float, float] | None:
        """(fx, fy, cx, cy) in pixels, at the stored image resolution (None: no calibration)."""
        P = self.projection
        if P is None:
            return None
        return float(P[0, 0]), float(P[1, 1]), float(P[0, 2]), float(P[1, 2])


def list_sequences(root: str | Path) -> list[str]:
    """Names of the sequences under ``ROOT/sequences``, sorted."""
    seq_dir = Path(root) / "sequences"
    if not seq_dir.is_dir():
        raise IngestError(
            f"{root}: not a KITTI odometry folder (no 'sequences/' directory); "
            "expected ROOT/sequences/NN/image_2/*.png"
        )
    return sorted(p.name for p in seq_dir.iterdir() if p.is_dir())


def read_calib(path: Path) -> dict[str, np.ndarray]:
    """Parse a KITTI ``calib.txt`` into {key: (3, 4) matrix}."""
    calib = {}
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        key, _, rest = line.partition(":")
        try:
            values = np.array([float(v) for v in rest.split()])
        except ValueError as exc:
            raise IngestError(f"{path}:{lineno}: not a number ({exc})") from None
        if values.size != 12:
            raise IngestError(
                f"{path}:{lineno}: calibration rows must hold 12 numbers (3x4), found {values.size}"
            )
        calib[key.strip()] = values.reshape(3, 4)
    return calib


def open_sequence(
    root: str | Path, name: str, camera: str = "image_2", require_calib: bool = True
) -> KittiSequence:
    """Validate and index one sequence: frame, time and pose counts must agree. A missing
    calib.txt (or camera row) is an error, or ``projection = None`` with ``require_calib=False``
    (the caller supplies the camera, e.g. from ``--fov``)."""
    root = Path(root)
    seq = root / "sequences" / name
    image_dir = seq / camera
    if not image_dir.is_dir():
        raise IngestError(f"{image_dir}: missing camera folder (expected one of {CAMERAS})")
    image_paths = sorted(image_dir.glob("*.png"))
    if not image_paths:
        raise IngestError(f"{image_dir}: no PNG images")
    for i, p in enumerate(image_paths):
        if p.stem != f"{i:06d}":
            raise IngestError(
                f"{image_dir}: frame {i:06d}.png is missing (found {p.name} in its place); "
                "frames must be numbered 000000.png, 000001.png, ... without gaps"
            )
    times_path = seq / "times.txt"
    if not times_path.is_file():
        raise IngestError(f"{times_path}: missing; KITTI sequences need one timestamp per frame")
    try:
        times = np.loadtxt(times_path, dtype=np.float64, ndmin=1)
    except ValueError as exc:
        raise IngestError(f"{times_path}: not a column of numbers ({exc})") from None
    if len(times) != len(image_paths):
        raise IngestError(
            f"{times_path}: {len(times)} timestamps for {len(image_paths)} images in {image_dir}"
        )
    calib_path = seq / "calib.txt"
    key = "P" + camera[-1]
    calib = read_calib(calib_path) if calib_path.is_file() else {}
    if key not in calib:
        if calib_path.is_file():  # a calib.txt without this camera's row is damaged, not absent
            raise IngestError(f"{calib_path}: no '{key}:' row for camera {camera}")
        if require_calib:
            raise IngestError(
                f"{calib_path}: missing camera calibration; give the camera's horizontal field "
                "of view with --fov DEG instead"
            )
    pose_path = root / "poses" / f"{name}.txt"
    poses = None
    if pose_path.is_file():
        poses = read_kitti_poses(pose_path)
        if len(poses) != len(image_paths):
            raise PoseFileError(
                f"{pose_path}: {len(poses)} poses for {len(image_paths)} images in {image_dir}; "
                "a KITTI pose file has one line per frame"
            )
    return KittiSequence(name, image_paths, times, poses, calib.get(key), camera, read_meta(seq))


PNG_GRAY_TYPES = (0, 4)
"""PNG colour types of a grayscale image (without / with alpha), from the IHDR chunk."""


def is_grayscale_png(data: bytes) -> bool:
    """Whether PNG bytes hold a single-channel (gray) image: the colour type byte of the IHDR
    chunk, which PNG requires first (signature 8 bytes, length 4, "IHDR" 4, size 8, depth 1)."""
    return len(data) > 25 and data[12:16] == b"IHDR" and data[25] in PNG_GRAY_TYPES


META_FILE = "meta.json"


def read_meta(seq: Path) -> dict:
    """A sequence folder's ``meta.json`` object ({} when there is none)."""
    path = seq / META_FILE
    if not path.is_file():
        return {}
    try:
        meta = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise IngestError(f"{path}: not readable JSON ({exc}); fix or delete it") from None
    if not isinstance(meta, dict):
        raise IngestError(f"{path}: must hold a JSON object, found {type(meta).__name__}")
    return meta


def read_frame(path: Path, rgb: bool = True) -> tuple[bytes, np.ndarray]:
    """(the file's bytes, the decoded (H, W, 3) uint8 image) of one frame: RGB, or
    OpenCV's BGR with ``rgb=False`` (enough to prove the file decodes). A grayscale PNG comes
    out with its channel repeated three times (OpenCV's ``IMREAD_COLOR``)."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise IngestError(f"{path}: cannot read image ({exc.strerror})") from None
    return data, decode_frame(data, path, rgb)


def decode_frame(data: bytes, path: Path | str, rgb: bool = True) -> np.ndarray:
    """:func:`read_frame`'s decode of a frame's file bytes already read (``path`` names the file
    in the error)."""
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
    if bgr is None:
        raise IngestError(f"{path}: not a decodable image (empty, truncated or not a PNG)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB) if rgb else bgr


def read_image(path: Path) -> np.ndarray:
    """Decode one frame to an (H, W, 3) uint8 RGB array."""
    return read_frame(path)[1]


def write_sequence(
    root: str | Path,
    name: str,
    frames: Iterable[np.ndarray],
    times_s: np.ndarray,
    projection: np.ndarray,
    poses: np.ndarray | None = None,
    camera: str = "image_2",
    meta: dict | None = None,
) -> Path:
    """Write a sequence in the KITTI layout; ``frames`` are (H, W, 3) uint8 RGB arrays.

    ``projection`` is the chosen camera's 3x4 matrix; it is written as every P row of calib.txt
    (one camera only). ``poses`` (N, 4, 4) camera-to-world go to ``ROOT/poses/NAME.txt``,
    ``meta`` (a JSON object) to ``meta.json``. Returns the sequence folder.
    """
    root = Path(root)
    seq = root / "sequences" / name
    (seq / camera).mkdir(parents=True, exist_ok=True)
    n = 0
    for i, frame in enumerate(frames):
        write_frame(seq / camera / f"{i:06d}.png", frame)
        n += 1
    return write_sequence_meta(root, name, n, times_s, projection, poses, camera, meta)


def write_frame(path: Path, frame: np.ndarray) -> None:
    """One (H, W, 3) uint8 RGB frame as the PNG at ``path``."""
    if not cv2.imwrite(str(path), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR)):
        raise IngestError(f"{path}: could not write image")


def write_sequence_meta(
    root: str | Path,
    name: str,
    n: int,
    times_s: np.ndarray,
    projection: np.ndarray,
    poses: np.ndarray | None = None,
    camera: str = "image_2",
    meta: dict | None = None,
) -> Path:
    """A sequence's times.txt, calib.txt and poses file, for its ``n`` frames already written
    (see :func:`write_sequence`); returns the sequence folder."""
    root = Path(root)
    seq = root / "sequences" / name
    times_s = np.asarray(times_s, dtype=np.float64)
    if len(times_s) != n:
        raise IngestError(f"{seq}: {len(times_s)} timestamps for {n} frames")
    np.savetxt(seq / "times.txt", times_s, fmt="%.6e")
    row = " ".join(f"{v:.12e}" for v in np.asarray(projection, dtype=np.float64).reshape(12))
    tr = " ".join(f"{v:.12e}" for v in np.eye(4)[:3].reshape(12))
    (seq / "calib.txt").write_text("".join(f"P{k}: {row}\n" for k in range(4)) + f"Tr: {tr}\n")
    if poses is not None:
        if len(poses) != n:
            raise IngestError(f"{seq}: {len(poses)} poses for {n} frames")
        (root / "poses").mkdir(parents=True, exist_ok=True)
        write_kitti_poses(root / "poses" / f"{name}.txt", poses)
    if meta is not None:
        (seq / META_FILE).write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    return seq
