"""Writing synthetic sequences to disk: the KITTI odometry layout, or an MCAP camera log.

``ROOT/sequences/NAME/image_2/NNNNNN.png``, ``times.txt`` (frame_index / 10 s), ``calib.txt``
(the renderer's K @ [I | 0]) and ``ROOT/poses/NAME.txt`` (camera-to-world, first = identity),
through :func:`ingest.kitti.write_sequence`. Frames are rendered lazily, one at a time.
:func:`generate_log` renders the same sequence into ``ROOT/NAME.mcap`` (foxglove schemas).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ingest.errors import IngestError
from ingest.kitti import write_frame, write_sequence, write_sequence_meta
from ingest.synth.motion import DriveStyle, drive, generate_motion, load_pose_file, rebase
from ingest.synth.randomise import Look, draw_look
from ingest.synth.render import MIN_SIZE, Renderer
from ingest.synth.road import EXTEND_M
from ingest.synth.sensor import Sensor, exposure_schedule, jpeg_round_trip
from ingest.synth.terrain import Terrain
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


WORLDS = ("train", "heldout", "classic", "train-roadside")
"""classic: the original, unrandomised world; train-roadside: the train family with the
roadside's setback and density drawn too (``randomise.TRAIN_ROADSIDE``)."""


def _check(num_frames, width, height, world, looks=None) -> None:
    if num_frames is not None and num_frames < 2:
        raise IngestError(f"generate_sequence: num_frames must be at least 2, got {num_frames}")
    if width < MIN_SIZE or height < MIN_SIZE:
        raise IngestError(
            f"generate_sequence: image size {width}x{height} is too small "
            f"(at least {MIN_SIZE}x{MIN_SIZE} pixels)"
        )
    if world not in WORLDS:
        raise IngestError(f"generate_sequence: world must be one of {WORLDS}, got {world!r}")
    if looks is not None and (world == "classic" or int(looks) < 1):
        raise IngestError(
            f"generate_sequence: looks must be >= 1 and needs a randomised world (train or "
            f"heldout), got looks={looks} with world {world!r}"
        )


def _followed(pose_file, num_frames, start, stride) -> np.ndarray:
    poses = load_pose_file(pose_file, num_frames, start, stride)
    if len(poses) < 2:
        raise IngestError(f"{pose_file}: only {len(poses)} frame(s) from {start}; need >= 2")
    return poses


@dataclass
class Shot:
    """A sequence ready to render: the camera's poses in the world it is rendered in (gravity
    aligned for a generated drive), the poses written (the same, re-based to start at the
    identity), its look and renderer, and per frame the exposure gain and the motion to the
    next frame (for motion blur)."""

    cams: np.ndarray  # (N, 4, 4) camera-to-world, render frame
    poses: np.ndarray  # (N, 4, 4) camera-to-world, first = identity: the ground truth written
    look: Look | None
    renderer: Renderer
    gains: np.ndarray  # (N,)
    motions: np.ndarray  # (N, 4, 4) inv(cams[i]) @ cams[i + 1] (the last repeats the one before)
    details: dict  # the sequence's metadata record (JSON values)

    def frame(self, i: int) -> np.ndarray:
        """Frame ``i`` as written (for the KITTI layout, after the look's JPEG round trip)."""
        img = self.render(i)
        return img if self.look is None else jpeg_round_trip(img, self.look.jpeg_quality)

    def render(self, i: int) -> np.ndarray:
        """Frame ``i`` straight from the renderer (what an MCAP log JPEG-encodes)."""
        if self.look is None:
            return self.renderer.render(self.cams[i], frame_index=i)
        return self.renderer.render(self.cams[i], frame_index=i, time_s=i / RATE_HZ,
                                    gain=float(self.gains[i]), motion=self.motions[i])  # fmt: skip

    @property
    def jpeg_quality(self) -> int:
        return 90 if self.look is None else self.look.jpeg_quality


def _drive(num_frames, seed, pose_file, start, stride, look):
    """(camera poses in the render frame, the terrain or None, the look as used)."""
    if pose_file is not None:
        cams = _followed(pose_file, num_frames, start, stride)
        # A followed path is the camera's own: no extra mount, its own hills and speed.
        return cams, None, None if look is None else replace(look, pitch_deg=0.0, roll_deg=0.0)
    if num_frames is None:
        raise IngestError("generate_sequence: give num_frames or a pose_file")
    if look is None:
        return generate_motion(num_frames, seed, RATE_HZ), None, None
    style = DriveStyle(look.max_speed, look.stop_probability, look.stop_s, look.min_radius_m,
                       look.starts_at_rest, slow_for_turns=True)  # fmt: skip
    terrain = Terrain.draw(np.random.default_rng([int(seed), 0x68696C6C]), look.max_grade)
    cams = drive(num_frames, seed, RATE_HZ, style, terrain, look.camera_height_m,
                 look.pitch_deg, look.roll_deg)  # fmt: skip
    return cams, terrain, look


def _poses(num_frames, width, height, seed, pose_file, start, stride, world="train", looks=None):
    """The written camera path of a sequence (see :func:`generate_sequence`), arguments checked."""
    _check(num_frames, width, height, world, looks)
    look = None if world == "classic" else draw_look(seed, world, looks)
    cams, _, _ = _drive(num_frames, seed, pose_file, start, stride, look)
    return rebase(cams)


def _setup(
    num_frames, width, height, seed, pose_file, start, stride, world="train", looks=None
) -> Shot:
    """The camera path, its world and renderer (see :func:`generate_sequence`)."""
    _check(num_frames, width, height, world, looks)
    look = None if world == "classic" else draw_look(seed, world, looks)
    cams, terrain, look = _drive(num_frames, seed, pose_file, start, stride, look)
    n = len(cams)
    motions = np.linalg.inv(cams[:-1]) @ cams[1:]
    motions = np.concatenate([motions, motions[-1:]])
    details = {"world": world, "seed": int(seed),
               "path": "generated" if pose_file is None else Path(pose_file).name}  # fmt: skip
    if look is None:
        world_ = World.build(cams, seed)
        return Shot(cams, rebase(cams), None, Renderer(world_, width, height), np.ones(n),
                    motions, details)  # fmt: skip
    world_ = World.build(cams, seed, look, terrain, n / RATE_HZ)
    sensor = Sensor(look.noise, look.vignette, look.shutter_ms / 1000.0, look.white_balance,
                    RATE_HZ)  # fmt: skip
    renderer = Renderer(world_, width, height, look.intrinsics(width, height), sensor)
    darkness = np.zeros(n)
    if world_.tunnel is not None:
        _, s_cam = world_.road.locate(cams[:, 0, 3], cams[:, 2, 3])
        darkness = np.array([world_.tunnel.darkness(s) for s in s_cam])
        details["tunnel_m"] = [round(world_.tunnel.s0 - EXTEND_M, 1),
                               round(world_.tunnel.s1 - EXTEND_M, 1)]  # fmt: skip
    gains = exposure_schedule(darkness, look.exposure, look.exposure_drift, seed, RATE_HZ)
    details["vehicles"] = len(world_.traffic) if world_.traffic is not None else 0
    details["look"] = look.to_json()
    return Shot(cams, rebase(cams), look, renderer, gains, motions, details)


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
    world: str = "train",
    looks: int | None = None,
) -> Path:
    """Render one synthetic sequence into ``root`` (KITTI layout); returns the sequence folder.

    Without ``pose_file`` the camera drives a generated path (``num_frames`` required). With
    it, frames ``start, start + stride, ...`` of that KITTI pose file (all remaining ones when
    ``num_frames`` is None), re-based so the first pose is the identity. ``world`` picks the
    family the sequence's look is drawn from (:mod:`.randomise`: "train", "heldout"; "classic"
    is the original unrandomised world); ``looks``: a pool of that many looks
    (:func:`~.randomise.draw_look`). Everything (look, path, world, sensor noise) comes
    from ``seed``: the same arguments give byte-identical PNGs. The draw is recorded in
    ``sequences/NAME/meta.json``. After each frame, ``progress(n_done)`` is called with the
    number of frames written so far, or ``progress.update(1)`` for a tqdm-like object.
    """
    shot = _setup(num_frames, width, height, seed, pose_file, start, stride, world, looks)

    def frames() -> Iterator[np.ndarray]:
        for i in range(len(shot.cams)):
            yield shot.frame(i)
            _tick(progress, i + 1)

    times = np.arange(len(shot.poses)) / RATE_HZ
    return write_sequence(root, name, frames(), times, shot.renderer.projection,
                          poses=shot.poses, camera=CAMERA, meta={"synth": shot.details})  # fmt: skip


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
    jpeg_quality: int | None = None,
    world: str = "train",
    looks: int | None = None,
) -> Path:
    """Render the same sequence as :func:`generate_sequence` into ``root/NAME.mcap`` instead: a
    Foxglove-style camera log (``foxglove.CompressedImage`` JPEG on ``/camera/image``, ground
    truth ``foxglove.PoseInFrame`` on ``/camera/pose``, ``foxglove.CameraCalibration`` on
    ``/camera/calibration``; zstd chunks, indexed), log times from :data:`LOG_START_NS` at 10 Hz.
    JPEG quality: ``jpeg_quality``, else the look's (90 for the classic world). The draw is
    recorded as the log's ``sequence`` metadata record (key ``synth``, JSON)."""

    shot = _setup(num_frames, width, height, seed, pose_file, start, stride, world, looks)
    frames = []
    for i in range(len(shot.cams)):
        frames.append(shot.render(i))
        _tick(progress, i + 1)
    quality = shot.jpeg_quality if jpeg_quality is None else jpeg_quality
    return _write_log(root, name, frames, shot.poses, shot.renderer.projection, quality,
                      shot.details)  # fmt: skip


def _write_log(root, name, frames, poses, projection, jpeg_quality, details) -> Path:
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
        metadata={"sequence": {"synth": json.dumps(details, sort_keys=True)}},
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
    world: str = "train"
    looks: int | None = None  # a pool of looks (draw_look); None: one per seed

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
            self.world,
            self.looks,
        )


def _render_part(job: SynthJob, lo: int, hi: int, root: Path | None):
    """Frames ``lo:hi`` of a job (worker side): PNGs written under ``root`` (KITTI layout; the
    count is returned), or, with ``root`` None, the frames themselves (for an MCAP log); with
    the sequence's projection, metadata record and JPEG quality."""
    shot = _setup(*job._args())
    about = (shot.renderer.projection, shot.details, shot.jpeg_quality)
    if root is None:
        return [shot.render(i) for i in range(lo, hi)], about
    folder = Path(root) / "sequences" / job.name / CAMERA
    for i in range(lo, hi):
        write_frame(folder / f"{i:06d}.png", shot.frame(i))
    return hi - lo, about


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
    jpeg_quality: int | None = None,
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

    about: list[tuple | None] = [None] * len(jobs)

    def finish(j: int) -> None:
        job = jobs[j]
        K, details, quality = about[j]
        if fmt == "mcap":
            parts = [frames[j][lo] for lo in sorted(frames[j])]
            frames[j] = {}
            q = quality if jpeg_quality is None else jpeg_quality
            paths[j] = _write_log(
                root, job.name, [f for p in parts for f in p], poses[j], K, q, details
            )
        else:
            times = np.arange(lengths[j]) / RATE_HZ
            paths[j] = write_sequence_meta(root, job.name, lengths[j], times, K, poses=poses[j],
                                           camera=CAMERA, meta={"synth": details})  # fmt: skip
        if done is not None:
            done(paths[j])

    def collect(j: int, lo: int, hi: int, result) -> None:
        nonlocal n_done
        out, about[j] = result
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
