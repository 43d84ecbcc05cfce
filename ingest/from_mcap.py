"""``ingest mcap``: camera logs (MCAP) -> clip store, through the parallel ingest engine.

One log = one sequence (named after the file; ``--sequence`` overrides for a single log).
Frames are the camera topic's messages in log order (frame number = position in the log; a
``--salvage`` that skips a damaged chunk leaves its frames' numbers out when the chunk's index
says how many it held, so the frames after it keep their numbers).
Timestamps are the message header stamp when present and nonzero, else the log time.
Poses come from a pose topic or a ``--poses`` file and are interpolated to each frame stamp
(linear in translation, slerp in rotation); a frame whose bracketing pose samples are more than
``max_pose_gap_s`` apart, or that lies outside the poses' time range, gets no pose, and the
report says how many. A log without poses is still ingested (for inference).

Compressed images (JPEG/PNG) are stored byte for byte with ``--encoding auto`` (the default),
after a decode that proves them readable; raw images are stored as PNG.

Intrinsics come from the log's calibration topic (``foxglove.CameraCalibration`` or ROS 2
``sensor_msgs/msg/CameraInfo``: K, width, height; the one topic, or the one in the camera
topic's namespace), scaled to the stored size. A log without one is stored without intrinsics
(a note says so; training, evaluation and inference refuse such a sequence) unless ``--fov DEG``
gives the camera's horizontal field of view (square pixels, centred principal point).
``--fov`` is refused for a log that has a calibration: that is the camera's own.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from core.camera import Pinhole
from core.out_path import check_out
from core.store.codec import encode_image
from core.store.writer import DEFAULT_FRAMES_PER_SHARD, check_sequence_name, empty_rows
from ingest.engine import IngestReport, SequencePlan, run_ingest
from ingest.errors import IngestError
from ingest.mcap.poses import poses_from_file
from ingest.mcap.reader import CameraLog, read_metadata
from ingest.recording import (
    KINDS,
    PoseOptions,
    Recording,
    camera_poses,
    carry_log,
    find_recording,
    read_log_frames,
    scan_recording,
)
from ingest.source_camera import check_fov, recording_camera, sequence_meta


def sequence_name_for(path: Path) -> str:
    """A store-safe sequence name from a log's file name."""
    name = re.sub(r"[^A-Za-z0-9._-]", "_", path.stem).lstrip("._-") or "log"
    return name[:128]


@dataclass
class McapOptions:
    camera_topic: str | None = None
    pose_topic: str | None = None
    poses_file: Path | None = None
    poses_format: str = "tum"
    max_pose_gap_s: float = 0.25
    encoding: str = "auto"
    resize: tuple[int, int] | None = None
    salvage: bool = False
    fov_deg: float | None = None
    """Horizontal field of view (degrees) of a camera the log has no calibration for."""
    world_frame: str | None = None
    """TF frame the camera poses are expressed in (default: the TF tree's root)."""
    camera_frame: str | None = None
    """TF frame of the camera (default: the images' header frame_id)."""
    pose_frame: str | None = None
    """Frame whose pose the pose topic gives (default: an Odometry's child_frame_id)."""

    def __post_init__(self) -> None:
        check_fov(self.fov_deg)


@dataclass
class McapSource:
    """Logs to ingest; after :meth:`plan`, it carries each log's scan for the workers."""

    paths: list[Path]
    options: McapOptions = field(default_factory=McapOptions)
    sequence: str | None = None
    logs: dict[str, CameraLog] = field(default_factory=dict)
    poses: dict[str, np.ndarray] = field(default_factory=dict)
    kinds: tuple[str, ...] = ("mcap", "rosbag2-mcap")
    """Recording kinds the command reads (``ingest rosbag``: all of :data:`KINDS`)."""
    command: str = "ingest mcap"

    def plan(self) -> list[SequencePlan]:
        if self.sequence and len(self.paths) > 1:
            raise IngestError("--sequence names one sequence; give one log, or drop --sequence")
        recs = [find_recording(p, self.kinds, self.command) for p in self.paths]
        names = [self.sequence or sequence_name_for(Path(r.stem)) for r in recs]
        for name in names:  # each becomes the store's shards/NAME/ and .ingest/NAME.json
            check_sequence_name(name)
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise IngestError(f"several logs would become sequence(s) {dupes}; rename the files")
        return [self._plan(r, n) for r, n in zip(recs, names, strict=True)]

    def _plan(self, rec: Recording, name: str) -> SequencePlan:
        o = self.options
        path = rec.path
        log = scan_recording(rec, o.camera_topic, o.pose_topic, o.salvage)
        n = len(log.log_times_ns)
        if n == 0:
            raise IngestError(f"{path}: camera topic {log.camera_topic} has no messages")
        notes = [f"{name}: {d}" for d in log.damage]
        gap = int(o.max_pose_gap_s * 1e9)
        pose_source = None
        if o.poses_file is not None:
            poses, stats = poses_from_file(
                o.poses_file,
                log.stamps_ns,
                fmt=o.poses_format,
                max_gap_ns=gap,
                frame_ids=log.frame_ids,
            )
            pose_source = f"--poses {Path(o.poses_file).name}"
        else:
            poses, stats, pose_notes = camera_poses(log, self.pose_options())
            notes += [f"{name}: {t}" for t in pose_notes]
            if stats is None:
                notes.append(
                    f"{name}: no pose topic, no TF and no --poses file: stored without poses"
                )
            else:
                pose_source = stats.pop("source", None)
        with_pose = int(np.isfinite(poses).all(axis=(1, 2)).sum())
        if stats is not None and with_pose < n:
            notes.append(
                f"{name}: {n - with_pose} of {n} frames have no pose (outside the poses' time "
                f"range, or bracketing samples more than {o.max_pose_gap_s} s apart): {stats}"
            )
        self.logs[name], self.poses[name] = log, poses
        width, height = self._size(log)
        cam = self._camera(log, width, height)
        if cam is None:
            notes.append(
                f"{name}: no camera calibration topic: stored without intrinsics, which "
                "training and inference refuse; re-ingest with --fov DEG to give the camera's "
                "horizontal field of view"
            )
        extra = {
            # The log's "sequence" metadata (e.g. the synthetic world's draw) rides along.
            **(read_metadata(rec.files[0]) if rec.backend == "mcap" else {}),
            "format": "mcap",
            "schema": log.schema_name,
            "pose_topic": log.pose_topic,
            "intrinsics_from": (
                "calibration topic"
                if log.intrinsics is not None
                else (f"--fov {o.fov_deg}" if o.fov_deg is not None else None)
            ),
        }
        if rec.kind != "mcap":  # only then: a single log's meta stays as it was
            extra.update(recording=rec.kind, files=[f.name for f in rec.files])
        if pose_source and pose_source != f"pose topic {log.pose_topic}":
            extra["poses_from"] = pose_source  # TF, or a body pose joined to the camera
        size = o.resize or (width, height)
        meta = sequence_meta(str(path.resolve()), log.camera_topic, cam, size, extra)
        fingerprint = self._fingerprint(rec, name)
        return SequencePlan(name, meta, n, fingerprint, with_pose, tuple(notes))

    def pose_options(self) -> PoseOptions:
        o = self.options
        return PoseOptions(
            pose_topic_given=o.pose_topic is not None,
            world_frame=o.world_frame,
            camera_frame=o.camera_frame,
            pose_frame=o.pose_frame,
            max_gap_ns=int(o.max_pose_gap_s * 1e9),
        )

    def _camera(self, log: CameraLog, width: int, height: int) -> Pinhole | None:
        """The log's camera at its frames' size: the calibration's, the --fov one, or None."""
        cam = recording_camera(log, (width, height), self.options.fov_deg)
        return cam.scaled(width, height) if cam is not None else None

    def _size(self, log: CameraLog) -> tuple[int, int]:
        for payload in read_log_frames(log, 0, len(log.log_times_ns) - 1, salvage=True):
            if payload.rgb is not None:
                return payload.rgb.shape[1], payload.rgb.shape[0]
        raise IngestError(f"{log.path}: no image of {log.camera_topic} decodes")

    def _fingerprint(self, rec: Recording, name: str) -> str:
        h = hashlib.sha256()
        for k, path in enumerate(rec.files):
            st = path.stat()
            with open(path, "rb") as f:
                h.update(f.read(1 << 20))
                f.seek(max(0, st.st_size - (1 << 20)))
                h.update(f.read())
            if k:  # every split's size and time; the first file's go in below, as before
                h.update(repr((path.name, st.st_size, st.st_mtime_ns)).encode())
        st = rec.files[0].stat()
        o = self.options
        h.update(
            repr(
                (
                    name,
                    st.st_size,
                    st.st_mtime_ns,
                    o.camera_topic,
                    o.pose_topic,
                    str(o.poses_file),
                    o.poses_format,
                    o.max_pose_gap_s,
                    o.encoding,
                    o.resize,
                    o.salvage,
                )
            ).encode()
        )
        if o.poses_file is not None:
            h.update(Path(o.poses_file).read_bytes())
        if o.fov_deg is not None:  # only then: older fingerprints stay valid
            h.update(f"fov={o.fov_deg!r}".encode())
        frames = (o.world_frame, o.camera_frame, o.pose_frame)
        if any(frames):
            h.update(f"frames={frames!r}".encode())
        if rec.kind != "mcap":
            h.update(f"recording={rec.kind}".encode())
        return h.hexdigest()

    def job(self, sequence: str, first: int, last: int, carry: bool = False) -> McapSource:
        """Just what a worker needs to read frames first..last (sent with each chunk): the
        scan's window of them, and with ``carry`` the bytes of the chunks they are in, for a
        worker on another machine, which cannot see the log."""
        log = self.logs[sequence]
        window = log.window(first, last)
        return McapSource(
            [],
            self.options,
            kinds=self.kinds,
            command=self.command,
            logs={sequence: carry_log(window) if carry else window},
            poses={sequence: self.poses[sequence][first - log.base : last - log.base + 1]},
        )

    def read_chunk(self, sequence: str, first: int, last: int) -> dict[str, list]:
        log, poses, o = self.logs[sequence], self.poses[sequence], self.options
        rows = empty_rows()
        rows["notes"] = []
        seen = set()
        # Compressed frames kept byte for byte are decoded only to prove them readable.
        passthrough = o.encoding == "auto" and o.resize is None
        for p in read_log_frames(log, first, last, salvage=o.salvage, rgb=not passthrough):
            seen.add(p.index)
            if p.rgb is None:
                if not o.salvage:
                    raise IngestError(
                        f"{log.path}: {p.error}; re-run with --salvage to skip such frames"
                    )
                rows["notes"].append(f"{sequence}: frame {p.index} skipped: {p.error}")
                continue
            img = p.rgb
            if o.resize is not None:
                img = cv2.resize(img, o.resize, interpolation=cv2.INTER_AREA)
            if passthrough and p.encoded is not None:
                blob, enc = p.encoded, p.encoded_format
            else:
                enc = "png" if o.encoding == "auto" else o.encoding
                blob = encode_image(img, enc)
            pose = poses[p.index - log.base]
            rows["frame"].append(int(log.frame_ids[p.index - log.base]))
            rows["timestamp_ns"].append(int(p.stamp_ns))
            rows["image"].append(blob)
            rows["encoding"].append(enc)
            rows["width"].append(img.shape[1])
            rows["height"].append(img.shape[0])
            rows["pose"].append(pose if np.isfinite(pose).all() else None)
        lost = sorted(set(range(first, last + 1)) - seen)
        if lost:
            if not o.salvage:
                raise IngestError(f"{log.path}: frames {lost[0]}..{lost[-1]} could not be read")
            rows["notes"].append(
                f"{sequence}: {len(lost)} frame(s) lost to damage in {first}..{last}"
            )
        return rows


def ingest_mcap(
    logs: list[str | Path],
    out: str | Path,
    options: McapOptions | None = None,
    sequence: str | None = None,
    frames_per_shard: int = DEFAULT_FRAMES_PER_SHARD,
    overwrite: bool = False,
    progress: bool = True,
    workers: int | None = 1,
    ray_address: str | None = None,
) -> IngestReport:
    """Ingest MCAP camera logs (``.mcap`` files, rosbag2 folders of MCAP splits) into the store
    at ``out`` (one sequence per log). ``sequence`` and ``out`` are checked before anything
    is read or written (:func:`check_target`)."""
    check_target(logs, out, sequence)
    source = McapSource([Path(p) for p in logs], options or McapOptions(), sequence)
    return _run(source, out, frames_per_shard, overwrite, progress, workers, ray_address)


def check_target(logs: list[str | Path], out: str | Path, sequence: str | None) -> None:
    """The user's sequence name (it names the store's files: ``shards/NAME/``,
    ``.ingest/NAME.json``) and ``out`` (not a file, not one of the logs or inside a rosbag2
    folder given as one), refused before the engine writes the resume state."""
    if sequence is not None:
        check_sequence_name(sequence)
    check_out(out, "--out", logs)


def _run(
    source: McapSource,
    out: str | Path,
    frames_per_shard: int = DEFAULT_FRAMES_PER_SHARD,
    overwrite: bool = False,
    progress: bool = True,
    workers: int | None = 1,
    ray_address: str | None = None,
) -> IngestReport:
    """The engine over ``source``, its progress bar named after the command."""
    return run_ingest(
        source,
        out,
        workers=workers,
        ray_address=ray_address,
        frames_per_shard=frames_per_shard,
        overwrite=overwrite,
        progress=progress,
        desc=source.command,
    )


def ingest_rosbag(bags: list[str | Path], out: str | Path, options: McapOptions | None = None,
                  sequence: str | None = None, **engine) -> IngestReport:  # fmt: skip
    """Ingest ROS recordings (ROS 1 ``.bag`` files, rosbag2 folders of sqlite3 or MCAP storage,
    ``.mcap`` files) into the store at ``out``: :func:`ingest_mcap`'s reading, options, engine
    keywords and output, one sequence per recording."""
    check_target(bags, out, sequence)
    source = McapSource(
        [Path(p) for p in bags], options or McapOptions(), sequence, kinds=KINDS,
        command="ingest rosbag",
    )  # fmt: skip
    return _run(source, out, **engine)
