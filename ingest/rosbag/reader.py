"""ROS 1 ``.bag`` files and rosbag2 folders of sqlite3 storage, through the ``rosbags`` library.

The scan and frame reading mirror :mod:`ingest.mcap.reader` and return the same
:class:`ingest.mcap.reader.CameraLog` / :class:`~ingest.mcap.reader.FramePayload`, so everything
above (poses, TF, calibration, ingest, ``deploy infer``) is one code path for every recording.
Messages are parsed by the typestore built from the definitions the bag carries; the decoded
objects have ROS's field names, which the message helpers in :mod:`ingest.mcap.decode` read.

Frames are located by log time: ``frame_offsets`` holds each frame's log time (ns) and
``frame_slots`` its position among the camera messages logged at that same time. A worker reads
frames ``first..last`` by asking the bag for the camera messages in that time range.

Damage: a message that does not deserialise fails with its topic and log time and "re-run with
--salvage" (which skips it); a file the library cannot read past some point fails with the
library's reason, naming the file (``--salvage`` keeps the frames read before it).
"""

from __future__ import annotations

import functools
import os
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ingest.errors import IngestError
from ingest.mcap.decode import pose_of, role_of, stamp_of
from ingest.mcap.errors import McapDamageError
from ingest.mcap.reader import (
    _SALVAGE_HINT,
    CameraLog,
    FramePayload,
    TopicInfo,
    _choose_camera,
    _choose_pose,
    _decoded_payload,
    _frame_id_of,
    _pick_calibration,
    _pose_arrays,
)
from ingest.tf import transforms_of

__all__ = ["list_bag_topics", "read_bag_frames", "scan_bag"]


def _reader(paths: list[Path]):
    from rosbags.highlevel import AnyReader, AnyReaderError

    try:
        reader = AnyReader([Path(p) for p in paths])
        reader.open()
    except (AnyReaderError, OSError, ValueError, KeyError) as exc:
        raise IngestError(
            f"{paths[0]}: cannot be read as a ROS bag ({type(exc).__name__}: {exc}); check the path, or that the recording is complete"
        ) from None
    return reader


def _source(path: Path) -> list[Path]:
    """What AnyReader opens: the .bag file, or the rosbag2 folder."""
    return [Path(path)]


def _role(msgtype: str) -> str | None:
    return role_of(msgtype, "cdr")


def list_bag_topics(path: str | os.PathLike) -> list[TopicInfo]:
    """Every topic of a ROS 1 bag or a rosbag2 folder, with its type, count and role."""
    reader = _reader(_source(Path(path)))
    try:
        out: dict[str, TopicInfo] = {}
        for c in reader.connections:
            have = out.get(c.topic)
            if have is not None:
                have.message_count = (have.message_count or 0) + int(c.msgcount)
                continue
            enc = "ros1" if not reader.is2 else "cdr"
            out[c.topic] = TopicInfo(
                c.topic,
                c.msgtype,
                "ros1msg" if enc == "ros1" else "ros2msg",
                enc,
                int(c.msgcount),
                _role(c.msgtype),
            )
        return list(out.values())
    finally:
        reader.close()


def scan_bag(
    path: str | os.PathLike,
    camera_topic: str | None = None,
    pose_topic: str | None = None,
    salvage: bool = False,
    *,
    files=None,
    tf_only: bool = False,
) -> CameraLog:
    """One pass over a ROS 1 bag or a sqlite3 rosbag2 folder (the rosbags library reads the
    messages; pixels are not decoded). The same rules as :func:`ingest.mcap.reader.scan_camera_log`
    for choosing the camera and pose topics, stamps and calibration; ``files`` are the bag's
    files (recorded for the fingerprint and the size check)."""
    path = Path(path)
    topics = list_bag_topics(path)
    chosen = "" if tf_only else _choose_camera(str(path), topics, camera_topic)
    chosen_pose = _choose_pose(path, topics, pose_topic)
    got = _BagPass(path, chosen, chosen_pose, salvage)
    got.read(tf_only)
    arr, slots = _frames_by_time(got.frames)
    pose_times, poses = _pose_arrays(got.poses)
    calibration = _pick_calibration(chosen, got.calib)
    files = tuple(str(f) for f in (files or [path]))
    sizes = tuple(_size(Path(f)) for f in files)
    return CameraLog(
        path=str(path),
        camera_topic=chosen,
        schema_name=next((t.schema_name for t in topics if t.topic == chosen), ""),
        log_times_ns=arr[:, 0].copy(),
        stamps_ns=arr[:, 1].copy(),
        intrinsics=calibration.intrinsics if calibration is not None else None,
        calibration_size=calibration.size if calibration is not None else None,
        pose_topic=chosen_pose,
        pose_times_ns=pose_times,
        poses=poses,
        damage=got.damage,
        indexed=True,
        frame_offsets=arr[:, 0].copy(),
        frame_slots=slots,
        file_size=sum(sizes),
        files=files,
        file_sizes=sizes,
        camera_frame=got.camera_frame,
        pose_frame=got.pose_frame,
        tf=got.tf,
        calibration=calibration,
        backend="rosbags",
        bag_types=got.types,
    )


class _BagPass:
    """The messages a bag scan keeps: the camera topic's log times and stamps, the pose topic's
    poses, the first message of each calibration topic and every TF transform; ``damage``: what
    a salvage skipped."""

    def __init__(self, path: Path, chosen: str, chosen_pose: str | None, salvage: bool):
        self.path, self.chosen, self.chosen_pose, self.salvage = path, chosen, chosen_pose, salvage
        self.damage: list[str] = []
        self.frames: list[tuple[int, int]] = []  # log time, stamp
        self.poses: list[tuple[int, np.ndarray]] = []
        self.calib: dict[str, object] = {}
        self.tf: list = []
        self.camera_frame = self.pose_frame = None
        self.types = None  # (the bag's message types, rosbag2 or not)

    def _hit(self, text: str) -> None:
        if not self.salvage:
            raise McapDamageError(f"{self.path}: {text}. {_SALVAGE_HINT}.") from None
        self.damage.append(text)

    def read(self, tf_only: bool) -> None:
        reader = _reader(_source(self.path))
        try:
            wanted = [
                c
                for c in reader.connections
                if (not tf_only and c.topic in (self.chosen, self.chosen_pose))
                or _role(c.msgtype) in ("calibration", "tf")
            ]
            it = reader.messages(connections=wanted)
            while True:
                try:
                    conn, t, raw = next(it)
                except StopIteration:
                    break
                except Exception as exc:  # the library's reader errors (a damaged file)
                    last = self.frames[-1][0] if self.frames else 0
                    self._hit(
                        f"reading stops after log time {last} ns ({type(exc).__name__}: {exc})"
                    )
                    break
                self._add(reader, conn, int(t), raw)
            self.types = (dict(reader.typestore.fielddefs), bool(reader.is2))
        finally:
            reader.close()

    def _add(self, reader, conn, t: int, raw) -> None:
        role = _role(conn.msgtype)
        if role == "calibration" and conn.topic in self.calib:
            return
        try:
            obj = reader.deserialize(raw, conn.msgtype)
            if conn.topic == self.chosen:
                self.frames.append((t, stamp_of(obj, t)))
                if self.camera_frame is None:
                    self.camera_frame = _frame_id_of(obj)
            elif conn.topic == self.chosen_pose:
                self.poses.append((stamp_of(obj, t), pose_of(conn.msgtype, obj)))
                if self.pose_frame is None:
                    self.pose_frame = str(getattr(obj, "child_frame_id", "") or "") or None
            elif role == "tf":
                self.tf.extend(transforms_of(obj, static=conn.topic.endswith("tf_static")))
            elif role == "calibration":
                self.calib[conn.topic] = obj
        except Exception as exc:
            self._hit(
                f"message on {conn.topic} at log time {t} ns does not parse ({type(exc).__name__}: {exc}); it is skipped"
            )


def _frames_by_time(frames: list[tuple[int, int]]) -> tuple[np.ndarray, np.ndarray]:
    """((N, 2) int64 log time, stamp, by log time (stable); (N,) int32 slots: each frame's
    position among the camera messages logged at the same time, in the bag's own order)."""
    arr = np.array(frames, dtype=np.int64).reshape(-1, 2)
    order = np.argsort(arr[:, 0], kind="stable")
    arr = arr[order]
    slots = np.zeros(len(arr), np.int32)
    for i in range(1, len(arr)):
        slots[i] = slots[i - 1] + 1 if arr[i, 0] == arr[i - 1, 0] else 0
    return arr, slots


def _size(path: Path) -> int:
    return path.stat().st_size if path.is_file() else 0


def carry_bag(log: CameraLog) -> CameraLog:
    """The scan with the raw bytes of each of its frames, read now (``carried``: position in
    the window -> bytes): what a Ray task on another node needs without the bag."""
    from dataclasses import replace

    carried = {}
    for k, raw in enumerate(_raw_frames(log)):
        carried[k] = raw
    return replace(log, carried=carried)


def _raw_frames(log: CameraLog) -> Iterator[bytes | None]:
    """The raw message bytes of every frame of the scan (window), in order; None for a frame
    the bag no longer holds."""
    n = len(log)
    if n == 0:
        return
    want = {
        (int(t), int(s)): k
        for k, (t, s) in enumerate(zip(log.frame_offsets, log.frame_slots, strict=True))
    }
    got: dict[int, bytes] = {}
    reader = _reader(_source(Path(log.path)))
    try:
        conns = [c for c in reader.connections if c.topic == log.camera_topic]
        seen: dict[int, int] = defaultdict(int)
        start, stop = int(log.frame_offsets.min()), int(log.frame_offsets.max()) + 1
        for _, t, raw in reader.messages(connections=conns, start=start, stop=stop):
            slot = seen[int(t)]
            seen[int(t)] += 1
            k = want.get((int(t), slot))
            if k is not None:
                got[k] = bytes(raw)
    finally:
        reader.close()
    for k in range(n):
        yield got.get(k)


def read_bag_frames(
    log: CameraLog, first: int, last: int, salvage: bool = False, rgb: bool = True
) -> Iterator[FramePayload]:
    """Decoded frames ``first..last`` of a bag scan, as :func:`ingest.mcap.reader.read_frames`."""
    from rosbags.typesys import Stores, get_typestore

    n, base = len(log), log.base
    if not (base <= first <= last < base + n):
        raise IngestError(
            f"{log.path}: frames {first}..{last} requested, but the scan of {log.camera_topic} has frames {base}..{base + n - 1}"
        )
    for f, size in zip(log.files, log.file_sizes, strict=True):
        if log.carried is None and _size(Path(f)) != size:
            raise IngestError(
                f"{f}: the file is {_size(Path(f))} bytes but was {size} when scanned; it changed since the scan, scan it again"
            )
    sub = log.window(first, last) if (first, last) != (base, base + n - 1) else log
    if log.carried is not None:
        raws = [log.carried.get(k - base) for k in range(first, last + 1)]
    else:
        raws = list(_raw_frames(sub))
    types, is2 = log.bag_types
    store = get_typestore(Stores.EMPTY)
    store.register(types)
    for i, raw in zip(range(first, last + 1), raws, strict=True):
        k = i - base
        t, stamp = int(log.log_times_ns[k]), int(log.stamps_ns[k])
        where = f"{log.camera_topic} at log time {t} ns"
        if raw is None:
            text = "the message is no longer in the bag; the file changed since the scan, scan it again"
            if not salvage:
                raise IngestError(f"{log.path}: {where}: {text}")
            yield FramePayload(i, stamp, None, None, None, f"{where}: {text}")
            continue
        deserialize = store.deserialize_cdr if is2 else store.deserialize_ros1
        parse = functools.partial(deserialize, raw, log.schema_name)
        # message None: a bag's bytes are not an MCAP channel's, so `deploy infer --mcap-out`
        # writes the frame as a foxglove CompressedImage instead of copying it.
        yield _decoded_payload(i, stamp, where, parse, log.schema_name, rgb, None)
