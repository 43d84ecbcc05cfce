"""Writing synthetic sequences to disk: the KITTI odometry layout, or an MCAP camera log.

``ROOT/sequences/NAME/image_2/NNNNNN.png``, ``times.txt`` (frame_index / 10 s), ``calib.txt``
(the renderer's K @ [I | 0]) and ``ROOT/poses/NAME.txt`` (camera-to-world, first = identity),
through :func:`ingest.kitti.write_sequence`. Frames are rendered lazily, one at a time.
:func:`generate_log` renders the same sequence into ``ROOT/NAME.mcap`` (foxglove schemas).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from ingest.errors import IngestError
from ingest.kitti import write_sequence
from ingest.synth.motion import generate_motion, load_pose_file
from ingest.synth.render import MIN_SIZE, Renderer
from ingest.synth.world import World

RATE_HZ = 10.0  # KITTI's frame rate


def _tick(progress: Any, n_done: int) -> None:
    """Report one more frame: ``progress.update(1)`` (tqdm-like) or ``progress(n_done)``."""
    if progress is None:
        return
    if hasattr(progress, "update"):
        progress.update(1)
    else:
        progress(n_done)


def _setup(num_frames, width, height, seed, pose_file, start, stride):
    """The camera path and a renderer of its world (see :func:`generate_sequence`)."""
    if num_frames is not None and num_frames < 2:
        raise IngestError(f"generate_sequence: num_frames must be at least 2, got {num_frames}")
    if width < MIN_SIZE or height < MIN_SIZE:
        raise IngestError(
            f"generate_sequence: image size {width}x{height} is too small "
            f"(at least {MIN_SIZE}x{MIN_SIZE} pixels)"
        )
    if pose_file is not None:
        poses = load_pose_file(pose_file, num_frames, start, stride)
        if len(poses) < 2:
            raise IngestError(f"{pose_file}: only {len(poses)} frame(s) from {start}; need >= 2")
    elif num_frames is None:
        raise IngestError("generate_sequence: give num_frames or a pose_file")
    else:
        poses = generate_motion(num_frames, seed, RATE_HZ)
    renderer = Renderer(World.build(poses, seed), width, height)
    return poses, renderer


def generate_sequence(
    root: str | Path,
    name: str,
    *,
    num_frames: int | None = None,
    width: int = 640,
    height: int = 192,
    seed: int = 0,
    pose_file: str | Path | None = None,
    start: int = 0,
    stride: int = 1,
    progress: Callable[[int], Any] | Any | None = None,
) -> Path:
    """Render one synthetic sequence into ``root`` (KITTI layout); returns the sequence folder.

    Without ``pose_file`` the camera follows :func:`generate_motion` (``num_frames`` required).
    With it, frames ``start, start + stride, ...`` of that KITTI pose file (all remaining ones
    when ``num_frames`` is None), re-based so the first pose is the identity. The world (road,
    objects, colours) and the sensor noise come from ``seed``: the same arguments give
    byte-identical PNGs. After each frame, ``progress(n_done)`` is called with the number of frames
    written so far, or ``progress.update(1)`` for a tqdm-like object.
    """
    poses, renderer = _setup(num_frames, width, height, seed, pose_file, start, stride)

    def frames() -> Iterator[np.ndarray]:
        for i, pose in enumerate(poses):
            yield renderer.render(pose, frame_index=i)
            _tick(progress, i + 1)

    times = np.arange(len(poses)) / RATE_HZ
    return write_sequence(
        root, name, frames(), times, renderer.projection, poses=poses, camera="image_2"
    )


LOG_START_NS = 1_700_000_000_000_000_000  # an absolute log time, as a recording would have


def generate_log(
    root: str | Path,
    name: str,
    *,
    num_frames: int | None = None,
    width: int = 640,
    height: int = 192,
    seed: int = 0,
    pose_file: str | Path | None = None,
    start: int = 0,
    stride: int = 1,
    progress: Callable[[int], Any] | Any | None = None,
    jpeg_quality: int = 90,
) -> Path:
    """Render the same sequence as :func:`generate_sequence` into ``root/NAME.mcap`` instead: a
    Foxglove-style camera log (``foxglove.CompressedImage`` JPEG on ``/camera/image``, ground
    truth ``foxglove.PoseInFrame`` on ``/camera/pose``, ``foxglove.CameraCalibration`` on
    ``/camera/calibration``; zstd chunks, indexed), log times from :data:`LOG_START_NS` at 10 Hz."""
    from ingest.mcap.writer import write_camera_log

    poses, renderer = _setup(num_frames, width, height, seed, pose_file, start, stride)
    frames = []
    for i, pose in enumerate(poses):
        frames.append(renderer.render(pose, frame_index=i))
        _tick(progress, i + 1)
    K = renderer.projection
    path = Path(root) / f"{name}.mcap"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    write_camera_log(
        tmp,
        frames,
        LOG_START_NS + np.round(np.arange(len(poses)) / RATE_HZ * 1e9).astype(np.int64),
        poses=poses,
        intrinsics=(K[0, 0], K[1, 1], K[0, 2], K[1, 2]),
        jpeg_quality=jpeg_quality,
    )
    tmp.replace(path)
    return path
