"""``deploy infer``: run a model over a camera log, frame by frame, and write its trajectory.

The source (``deploy.sources``: KITTI sequence folder, MCAP log, rosbag2 folder, ROS 1 bag,
store sequence) streams one
decoded frame at a time; each frame is resampled from the source's calibration into the
model's canonical camera (``core.camera.canonical_frame``, the rule training used; a source
without calibration needs ``fov_deg``, ``--fov``) and stepped against the previous one
(``deploy.runtime``), so memory is flat in the log length apart from the trajectory itself (16
doubles per frame). Decoding and resampling run one thread ahead of the network
(:data:`PREFETCH` frames at most).

Recurrent state: the ConvGRU state is carried from pair to pair and reset to zeros every
``reset_every`` pairs. The default is the training clip's pair count (``data.clip_length - 1``,
stored in the package): the model then never runs longer from one state than it was trained
to, and the result equals ``evaluate checkpoint --state reset`` (windows of T frames sharing one
frame, tested). ``reset_every=0`` carries the state over the whole log (``--state carry``).

A frame whose image does not decode is reported (``skipped``) and left out: the next good
frame is paired with the last good one (a longer step, as random frame skipping showed the
model in training). The trajectory starts at the ground truth's pose of the first frame when
the source has one (so the two can be compared without alignment), else at the identity.

Outputs in ``out_dir`` (named after the sequence, e.g. ``05``)::

    NAME.txt          KITTI pose file, one row per frame (13 columns, frame position first,
                      when some frames were skipped: the convention `evaluate poses` reads)
    NAME.tum          TUM file: seconds (the frame stamps), tx ty tz qx qy qz qw
    NAME.mcap         with --mcap-out: camera topic + /vo/pose, /tf, /vo/path (deploy.mcap_out)
    summary.json      frames, skipped (with reasons), model, frames/s; with ground truth: the
                      KITTI metrics (t_rel at metric scale, t_rel after scale alignment and the
                      fitted scale: ``core.metrics``) and ``pair_errors``, the per-pair table of
                      the model beside zero motion and constant step (``core.pair_table``; its
                      rows pair by pair for short sequences)

A sequence too short for any 100 m segment has no t_rel: the per-pair table (translation error
m, rotation error deg, scale ratio |t_est| / |t_gt|) is what says how the model did; the CLI
prints it then.
"""

from __future__ import annotations

import json
import os
import queue
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from core import geometry, metrics
from core.camera import Pinhole, canonical_frame
from core.out_path import check_out
from core.pair_table import pair_summary
from core.store.writer import check_sequence_name
from core.trajectory_io import write_kitti_poses, write_tum
from deploy.runtime import open_model
from deploy.sources import SourceError, open_source


@dataclass
class InferResult:
    sequence: str
    frames: int
    estimated: int
    skipped: list[tuple[int, str]]
    outputs: dict[str, str]
    seconds: float
    metrics: metrics.KittiResult | None = None
    notes: list[str] = field(default_factory=list)
    pairs: dict[str, metrics.PairErrors] | None = None
    """With ground truth: the per-pair errors of ``model``, ``zero motion``, ``constant step``."""
    scored_from: int = 0
    """The frame the metrics and ``pairs`` start at (ground truth that starts late)."""

    @property
    def fps(self) -> float:
        return self.estimated / self.seconds if self.seconds > 0 else float("nan")


PREFETCH = 4
"""Frames decoded and resized ahead of the network, on a thread: image decoding and resizing
release the GIL, as ONNX Runtime and torch do, so they overlap the step (at most this many
frames in memory)."""


def _prefetched(frames: Iterator, to_model, depth: int = PREFETCH) -> Iterator:
    """(frame, ``to_model(frame)`` or None) from ``frames``, produced on a thread."""
    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()
    end = object()

    def put(item) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def work() -> None:
        try:
            for f in frames:
                img = to_model(f) if f.rgb is not None else None
                if not put((f, img)):
                    return
        except BaseException as exc:  # re-raised in the consumer, with its traceback
            put(exc)
        put(end)

    t = threading.Thread(target=work, name="infer-decode", daemon=True)
    t.start()
    try:
        while (item := q.get()) is not end:
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()  # the consumer stopped early (an error, Ctrl-C): let the thread end
        t.join(timeout=5)


def infer(
    model: str | Path,
    source: str | Path,
    out_dir: str | Path,
    *,
    sequence: str | None = None,
    camera: str | None = None,
    camera_topic: str | None = None,
    pose_topic: str | None = None,
    reset_every: int | None = None,
    mcap_out: bool = False,
    path_every: int = 10,
    threads: int | None = None,
    fov_deg: float | None = None,
    frames: dict | None = None,
    progress: bool = True,
    log=print,
) -> InferResult:
    """Run ``model`` (package or checkpoint directory) over ``source``; see the module docstring.
    ``fov_deg``: the horizontal field of view (degrees) of a source without calibration.
    ``frames``: ``world_frame`` / ``camera_frame`` / ``pose_frame`` of a recording's TF tree.
    The sequence's name (it names the outputs) and ``out_dir`` are checked before anything is
    written."""
    if sequence is not None:
        check_sequence_name(sequence)
    opened = open_model(model, threads=threads)
    src = open_source(
        source,
        sequence=sequence,
        camera_topic=camera_topic,
        pose_topic=pose_topic,
        camera=camera,
        frames=frames,
    )
    # A name from the source itself (a KITTI folder's) names the outputs too: OUT/NAME.txt.
    check_sequence_name(src.name, f"{src.path}: sequence name")
    check_out(out_dir, "--out", [model])  # not a file, not inside the model (read-only so far)
    every = opened.reset_every if reset_every is None else int(reset_every)
    to_model = _to_model(src, opened.camera, fov_deg)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    writer = _mcap_writer(out, src, path_every) if mcap_out else None
    track, seconds, outputs = _stream(src, opened.runner, to_model, every, writer, progress)
    for pos, why in track.skipped:
        log(f"skipped frame {pos}: {why}")
    outputs = {**_write_trajectory(out, src.name, track), **outputs}
    result = InferResult(
        src.name,
        track.frames,
        int(track.have.sum()),
        track.skipped,
        outputs,
        seconds,
        notes=src.notes,
    )
    if src.has_gt:
        _score(result, src.gt, track.est)
    summary = _summary(result, source, src, opened, every)
    path = out / "summary.json"
    with _atomic(path) as tmp:  # last: its presence says the run finished
        tmp.write_text(json.dumps(summary, indent=1, default=float) + "\n")
    result.outputs["summary"] = str(path)
    return result


@dataclass
class _Track:
    """The trajectory of a run, one row per source frame (``have``: estimated)."""

    est: np.ndarray
    """(n, 4, 4) camera-to-world poses (the first estimated frame's ground truth or identity as
    world); NaN where not estimated."""
    have: np.ndarray
    stamps: np.ndarray
    """(n,) int64 nanoseconds of each estimated frame."""
    skipped: list[tuple[int, str]] = field(default_factory=list)
    """(frame position, why) of the frames left out."""

    @classmethod
    def empty(cls, n: int) -> _Track:
        return cls(np.full((n, 4, 4), np.nan), np.zeros(n, bool), np.zeros(n, np.int64))

    @property
    def frames(self) -> int:
        return len(self.have)


def _mcap_writer(out: Path, src, path_every: int):
    """The ``--mcap-out`` writer of ``OUT/NAME.mcap`` (``deploy.mcap_out``)."""
    from deploy.mcap_out import TrajectoryMcapWriter

    return TrajectoryMcapWriter(
        out / f"{src.name}.mcap",
        camera_topic=src.camera_topic,
        camera_schema=src.camera_schema,
        path_every=path_every,
    )


def _stream(src, runner, to_model, every: int, writer, progress: bool):
    """Step ``runner`` over the frames of ``src``: ``(track, seconds, outputs)``, ``outputs``
    holding the finished MCAP's path when there is a ``writer`` (aborted on an error)."""
    from tqdm import tqdm

    try:
        start = time.perf_counter()
        bar = tqdm(
            total=src.num_frames, desc=f"infer {src.name}", unit="frame", disable=not progress
        )
        track = _step_frames(src, runner, to_model, every, writer, bar)
        bar.close()
        seconds = time.perf_counter() - start
        outputs = {"mcap": str(writer.finish())} if writer is not None else {}
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    return track, seconds, outputs


def _step_frames(src, runner, to_model, every: int, writer, bar) -> _Track:
    """The frame loop: compose the steps, reset the state every ``every`` pairs (0: never)."""
    track = _Track.empty(src.num_frames)
    runner.reset()
    prev, pairs = None, 0
    for f, img in _prefetched(src.frames(), to_model):
        bar.update(1)
        if writer is not None:
            writer.image(f.stamp_ns, f.rgb, f.message)
        if img is None:
            track.skipped.append((f.pos, f.error or "no image"))
            continue
        if prev is None:
            start_pose = src.gt[f.pos]
            pose = start_pose.copy() if np.isfinite(start_pose).all() else np.eye(4)
        else:
            if every and pairs == every:
                runner.reset()
                pairs = 0
            pose = pose @ geometry.pose6_to_matrix(runner.step(prev, img))
            pairs += 1
        prev = img
        track.est[f.pos], track.have[f.pos], track.stamps[f.pos] = pose, True, f.stamp_ns
        if writer is not None:
            writer.pose(f.stamp_ns, pose)
    return track


def _write_trajectory(out: Path, name: str, track: _Track) -> dict[str, str]:
    """``NAME.txt`` (KITTI) and ``NAME.tum`` of the estimated frames: their paths by kind."""
    est, have = track.est, track.have
    kitti_path, tum_path = out / f"{name}.txt", out / f"{name}.tum"
    # Each output is written beside and renamed: a run killed while writing leaves no short
    # trajectory that reads as a whole one (a cut KITTI file is still a valid KITTI file).
    with _atomic(kitti_path) as tmp:
        write_kitti_poses(tmp, est[have], None if have.all() else np.flatnonzero(have))
    with _atomic(tum_path) as tmp:
        write_tum(tmp, track.stamps[have] / 1e9, est[have])
    return {"kitti": str(kitti_path), "tum": str(tum_path)}


def _score(result: InferResult, gt: np.ndarray, est: np.ndarray) -> None:
    """Fill ``result``'s metrics and per-pair errors from ground truth ``gt`` (n, 4, 4), on
    its longest run without a gap (:func:`gt_window`; a note says so when that is not all)."""
    n = result.frames
    a, b = gt_window(gt)
    if (a, b) != (0, n):
        result.notes = [
            *result.notes,
            f"ground truth covers frames {a}-{b - 1} of 0-{n - 1} (its longest run without "
            "a gap): the metrics and the per-pair table score those frames only",
        ]
    gt_w, est_w = gt[a:b], est[a:b]  # the metrics re-base: no need to move est
    if np.isfinite(est_w).all(axis=(1, 2)).sum() >= 2:
        result.metrics = metrics.kitti_metrics(gt_w, est_w, "none")
        result.pairs = pair_errors_with_baselines(gt_w, est_w)
        result.scored_from = a


def _summary(result: InferResult, source, src, opened, every: int) -> dict:
    """``summary.json``'s content (see the module docstring)."""
    return {
        "sequence": result.sequence,
        "source": str(source),
        "source_kind": src.kind,
        "model": opened.source,
        "model_version": opened.version,
        "runtime": opened.runner.runtime,
        "reset_every": every,
        "frames": result.frames,
        "estimated": result.estimated,
        "skipped": [{"frame": p, "why": w} for p, w in result.skipped],
        "seconds": round(result.seconds, 3),
        "frames_per_s": round(result.fps, 2),
        "outputs": result.outputs,
        "notes": result.notes,
        "metrics": result.metrics.as_dict() if result.metrics else None,
        "pair_errors": pair_summary(result.pairs, first=result.scored_from)
        if result.pairs
        else None,
    }


def gt_window(gt: np.ndarray) -> tuple[int, int]:
    """``(a, b)``: the longest run of frames ``a .. b-1`` whose ground-truth poses are all
    finite (the first such run on a tie). A log whose pose topic starts late, stops early or
    drops out is scored on it: the segment metric and the per-pair errors need consecutive
    ground truth."""
    ok = np.isfinite(gt).all(axis=(1, 2))
    best, start = (0, 0), None
    for i, good in enumerate([*ok, False]):
        if good and start is None:
            start = i
        elif not good and start is not None:
            if i - start > best[1] - best[0]:
                best = (start, i)
            start = None
    return best


def pair_errors_with_baselines(gt: np.ndarray, est: np.ndarray) -> dict[str, metrics.PairErrors]:
    """The per-pair errors of the estimate (``model``) and of the baselines that need no
    training data (``deploy.evaluate.baselines.pair_baselines``), in the table's order."""
    from deploy.evaluate.baselines import pair_baselines

    out = {"model": metrics.pair_errors(gt, est)}
    for name, traj in pair_baselines(gt).items():
        out[name] = metrics.pair_errors(gt, traj)
    return out


def _to_model(src, camera: Pinhole, fov_deg: float | None):
    """The function taking a source frame to the model's input: resampled from the source's
    calibration, or from the ``fov_deg`` camera at the frame's size, into ``camera``."""
    if src.intrinsics is not None and fov_deg is not None:
        raise SourceError(
            f"{src.path}: the source has its own camera calibration "
            f"({src.intrinsics.describe()}); --fov is for sources without one: drop it"
        )
    if src.intrinsics is None and fov_deg is None:
        raise SourceError(
            f"{src.path}: sequence {src.name} has no camera calibration, so its frames cannot be "
            "resampled into the model's camera; give the camera's horizontal field of view "
            "with --fov DEG"
        )
    if fov_deg is not None:
        Pinhole.from_fov(fov_deg, 2, 2)  # a bad value fails here, not on the decode thread

    def to_model(f):
        h, w = f.rgb.shape[:2]
        cam = src.intrinsics or Pinhole.from_fov(fov_deg, w, h)
        return canonical_frame(f.rgb, cam, camera, f"{src.path} frame {f.index}")

    return to_model


@contextmanager
def _atomic(path: Path):
    """A temporary path beside ``path``, renamed onto it when the block ends without error."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
