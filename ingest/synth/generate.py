"""Writing synthetic sequences to disk: the KITTI odometry layout, or an MCAP camera log.

``ROOT/sequences/NAME/image_2/NNNNNN.png``, ``times.txt`` (frame_index / 10 s), ``calib.txt``
(the renderer's K @ [I | 0]) and ``ROOT/poses/NAME.txt`` (camera-to-world, first = identity),
through :func:`ingest.kitti.write_sequence`. Frames are rendered lazily, one at a time.
:func:`generate_log` renders the same sequence into ``ROOT/NAME.mcap`` (foxglove schemas).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ingest.errors import IngestError
from ingest.kitti import write_frame, write_sequence, write_sequence_meta
from ingest.synth.motion import generate_motion, load_pose_file
from ingest.synth.render import MIN_SIZE, Renderer, kitti_projection
from ingest.synth.world import World

RATE_HZ = 10.0  # KITTI's frame rate
CAMERA = "image_2"  # KITTI's left colour camera: the folder the frames go to
MIN_CHUNK = 50  # frames: a sequence is split across workers no finer (each part builds the world)


def _tick(progress: Any, n_done: int, n_new: int = 1) -> None:
    """Report ``n_new`` more frames, ``n_done`` in all: ``progress.update(n_new)`` (tqdm-like)
    or ``progress(n_done)``."""
    if progress is None:
        return
    if hasattr(progress, "update"):
        progress.update(n_new)
    else:
        progress(n_done)


def _poses(num_frames, width, height, seed, pose_file, start, stride) -> np.ndarray:
    """The camera path of a sequence (see :func:`generate_sequence`), arguments checked."""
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
        return poses
    if num_frames is None:
        raise IngestError("generate_sequence: give num_frames or a pose_file")
    return generate_motion(num_frames, seed, RATE_HZ)


def _setup(num_frames, width, height, seed, pose_file, start, stride):
    """The camera path and a renderer of its world (see :func:`generate_sequence`)."""
    poses = _poses(num_frames, width, height, seed, pose_file, start, stride)
    return poses, Renderer(World.build(poses, seed), width, height)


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
        root, name, frames(), times, renderer.projection, poses=poses, camera=CAMERA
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

    poses, renderer = _setup(num_frames, width, height, seed, pose_file, start, stride)
    frames = []
    for i, pose in enumerate(poses):
        frames.append(renderer.render(pose, frame_index=i))
        _tick(progress, i + 1)
    return _write_log(root, name, frames, poses, renderer.projection, jpeg_quality)


def _write_log(root, name, frames, poses, projection, jpeg_quality) -> Path:
    """``root/NAME.mcap`` from rendered frames, written beside and renamed: whole or absent."""
    from ingest.mcap.writer import write_camera_log

    K = projection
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


@dataclass(frozen=True)
class SynthJob:
    """One sequence to render: its name and the arguments of :func:`generate_sequence`."""

    name: str
    num_frames: int | None = None
    width: int = 640
    height: int = 192
    seed: int = 0
    pose_file: str | Path | None = None
    start: int = 0
    stride: int = 1

    def poses(self) -> np.ndarray:
        return _poses(*self._args())

    def _args(self):
        return (
            self.num_frames,
            self.width,
            self.height,
            self.seed,
            self.pose_file,
            self.start,
            self.stride,
        )


def _render_part(job: SynthJob, lo: int, hi: int, root: Path | None) -> list[np.ndarray] | int:
    """Frames ``lo:hi`` of a job (worker side): PNGs written under ``root`` (KITTI layout; the
    count is returned), or, with ``root`` None, the frames themselves (for an MCAP log)."""
    poses, renderer = _setup(*job._args())
    if root is None:
        return [renderer.render(poses[i], frame_index=i) for i in range(lo, hi)]
    folder = Path(root) / "sequences" / job.name / CAMERA
    for i in range(lo, hi):
        write_frame(folder / f"{i:06d}.png", renderer.render(poses[i], frame_index=i))
    return hi - lo


def _parts(
    lengths: list[int], workers: int, min_chunk: int = MIN_CHUNK
) -> list[tuple[int, int, int]]:
    """(job, lo, hi) work units: whole sequences, split into equal parts of at least
    ``min_chunk`` frames while there are fewer units than workers (each part builds its
    world again, so no finer than that), longest first."""
    splits = [1] * len(lengths)
    while sum(splits) < workers:
        j = max(range(len(lengths)), key=lambda k: lengths[k] / splits[k])
        if lengths[j] / (splits[j] + 1) < min_chunk:
            break
        splits[j] += 1
    units = []
    for j, (n, k) in enumerate(zip(lengths, splits, strict=True)):
        edges = np.linspace(0, n, k + 1).round().astype(int).tolist()
        units += [(j, a, b) for a, b in zip(edges[:-1], edges[1:], strict=True)]
    return sorted(units, key=lambda u: u[1] - u[2])  # longest first


def generate_many(
    root: str | Path,
    jobs: list[SynthJob],
    *,
    fmt: str = "kitti",
    workers: int = 1,
    progress: Callable[[int], Any] | Any | None = None,
    jpeg_quality: int = 90,
    done: Callable[[Path], Any] | None = None,
    min_chunk: int = MIN_CHUNK,
) -> list[Path]:
    """Render ``jobs`` into ``root`` (``fmt`` "kitti": the KITTI layout; "mcap": one log each)
    over ``workers`` processes; returns the written paths in job order.

    Work is split by frames, not only by sequence: a long sequence is rendered by several
    workers at once (each builds the same world from the seed; frames and their sensor noise
    depend only on the seed and the frame index), so the output is byte for byte that of
    :func:`generate_sequence` / :func:`generate_log`. A KITTI sequence's poses, times and
    calibration are written after all of its frames, an MCAP log whole and renamed last, so a
    sequence cut short never looks complete. ``progress`` gets frames (as in
    :func:`generate_sequence`); ``done(path)`` is called as each sequence is finished. No part
    is shorter than ``min_chunk`` frames (each part builds its world: ~0.4 s).
    """
    from concurrent.futures import ProcessPoolExecutor, as_completed

    root = Path(root)
    if fmt not in ("kitti", "mcap"):
        raise IngestError(f"generate_many: format must be kitti or mcap, got {fmt!r}")
    poses = [job.poses() for job in jobs]  # checks every job's arguments before any work
    lengths = [len(p) for p in poses]
    units = _parts(lengths, max(int(workers), 1), min_chunk)
    for job in jobs if fmt == "kitti" else ():
        (root / "sequences" / job.name / CAMERA).mkdir(parents=True, exist_ok=True)
    remaining = [0] * len(jobs)
    for j, _, _ in units:
        remaining[j] += 1
    frames: list[dict[int, list]] = [{} for _ in jobs]
    paths: list[Path | None] = [None] * len(jobs)
    n_done = 0

    def finish(j: int) -> None:
        job = jobs[j]
        K = kitti_projection(job.width, job.height)
        if fmt == "mcap":
            parts = [frames[j][lo] for lo in sorted(frames[j])]
            frames[j] = {}
            paths[j] = _write_log(
                root, job.name, [f for p in parts for f in p], poses[j], K, jpeg_quality
            )
        else:
            times = np.arange(lengths[j]) / RATE_HZ
            paths[j] = write_sequence_meta(
                root, job.name, lengths[j], times, K, poses=poses[j], camera=CAMERA
            )
        if done is not None:
            done(paths[j])

    def collect(j: int, lo: int, hi: int, out) -> None:
        nonlocal n_done
        if fmt == "mcap":
            frames[j][lo] = out
        n_done += hi - lo
        _tick(progress, n_done, hi - lo)
        remaining[j] -= 1
        if remaining[j] == 0:
            finish(j)

    dest = root if fmt == "kitti" else None
    if workers <= 1:
        for j, lo, hi in sorted(units):
            collect(j, lo, hi, _render_part(jobs[j], lo, hi, dest))
        return paths
    with ProcessPoolExecutor(min(int(workers), len(units))) as pool:
        futures = {
            pool.submit(_render_part, jobs[j], lo, hi, dest): (j, lo, hi) for j, lo, hi in units
        }
        for f in as_completed(futures):
            collect(*futures[f], f.result())
    return paths
