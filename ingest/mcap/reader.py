"""Read camera logs from MCAP files: topics, a one-pass scan, frame payloads, poses.

* :func:`list_topics` - every topic with its schema, count and role (image / pose / calibration).
* :func:`scan_camera_log` - one pass over the file that reads message headers (not pixels) and
  returns a picklable :class:`CameraLog`: frame log times and stamps, intrinsics, poses, the
  damage skipped, and where each frame lies in the file.
* :func:`read_frames` - the decoded frames ``first..last`` of a scan, seeking straight to the
  chunks that hold them; usable from a worker process that only has the CameraLog.

Times are integer nanoseconds. A frame's *stamp* is its header stamp when present and nonzero,
else its log time. Frames are numbered in log order: by log time, then by position in the file
(so several messages at one log time keep the order they were written in).

Damage: with ``salvage=False`` a truncated file, a chunk with a bad CRC, a chunk that does not
decompress, or a record/message that does not parse raises :class:`McapDamageError` (file, byte
offset or log time, what is wrong, and to re-run with ``--salvage``). With ``salvage=True`` the
scan keeps every frame before the damage and, when the file's summary and chunk indexes are
intact (or the damaged chunk's framing is), the frames after it, and lists what was lost in
``CameraLog.damage``.
"""

from __future__ import annotations

import functools
import os
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field, replace

import numpy as np
from mcap.records import Message, Schema

from ingest.errors import IngestError
from ingest.mcap.container import (
    MAGIC,
    ChunkDamage,
    Damage,
    Item,
    StreamState,
    read_container,
    read_summary,
    record_bytes,
    walk_indexed,
    walk_stream,
)
from ingest.mcap.decode import (
    IMAGE_SCHEMAS,
    MessageParser,
    PixelDecodeError,
    decode_image,
    pose_of,
    role_of,
    stamp_of,
)
from ingest.mcap.errors import McapDamageError, McapTopicError
from ingest.mcap.poses import body_to_optical as _body_to_optical

__all__ = [
    "CameraLog",
    "FramePayload",
    "TopicInfo",
    "list_topics",
    "read_frames",
    "read_metadata",
    "scan_camera_log",
]

_SALVAGE_HINT = "Re-run with --salvage to keep the frames before the damage (and after it where the file's index allows skipping the damaged part)"


@dataclass
class TopicInfo:
    """One topic of an MCAP file. ``message_count`` is None when unknown (no statistics, or the
    file is damaged); ``role`` is "image", "pose", "calibration" or None."""

    topic: str
    schema_name: str
    schema_encoding: str
    message_encoding: str
    message_count: int | None
    role: str | None


@dataclass
class CameraLog:
    """What one scan of a camera log found (picklable; holds no open file).

    ``log_times_ns`` / ``stamps_ns``: (N,) int64 per frame in log order; the stamp is the image
    header stamp when present and nonzero, else the log time. ``intrinsics``: (fx, fy, cx, cy) in
    pixels from the first calibration message, ``calibration_size``: its (width, height).
    ``pose_times_ns`` (M,) int64 (pose stamps, same rule) and ``poses`` (M, 4, 4) float64:
    camera-optical-to-world (KITTI axes), sorted by time. ``damage``: what a salvage scan skipped
    (empty when clean). ``indexed``: the summary and chunk indexes are intact.
    ``frame_offsets`` (N,) int64 / ``frame_slots`` (N,) int32: byte offset of the chunk (or
    standalone message record) holding each frame and the frame's record position inside it;
    ``camera_channels``: channel id -> (Schema, message encoding) of the camera topic;
    ``file_size``: bytes at scan time (a changed file is refused by :func:`read_frames`).
    ``base``: the scan index of the first frame held (0, or ``first`` of a :meth:`window`).
    ``frame_ids`` (N,) int64: each frame's number in the log, its position among the camera
    topic's messages; equal to 0..N-1 unless a salvage skipped a chunk whose message index said
    how many frames it held (those numbers are then left out, not reused). ``carried``: byte
    offset -> the bytes of the record there (see :meth:`carry`), read instead of the file.
    """

    path: str
    camera_topic: str
    schema_name: str
    log_times_ns: np.ndarray
    stamps_ns: np.ndarray
    intrinsics: tuple[float, float, float, float] | None
    calibration_size: tuple[int, int] | None
    pose_topic: str | None
    pose_times_ns: np.ndarray
    poses: np.ndarray
    damage: list[str] = field(default_factory=list)
    indexed: bool = False
    frame_offsets: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    frame_slots: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    camera_channels: dict[int, tuple[Schema, str]] = field(default_factory=dict)
    file_size: int = 0
    frame_ids: np.ndarray | None = None
    base: int = 0
    carried: dict[int, bytes] | None = None
    files: tuple[str, ...] = ()
    file_sizes: tuple[int, ...] = ()
    camera_frame: str | None = None
    pose_frame: str | None = None
    tf: list = field(default_factory=list)
    calibration: object | None = None
    backend: str = "mcap"
    """"mcap" (this module reads the files) or "rosbags" (:mod:`ingest.rosbag.reader`); read
    and carry any log through :func:`ingest.recording.read_log_frames` / ``carry_log``."""
    bag_types: tuple | None = None
    """rosbags backend: (the bag's message types, rosbag2 or not), to parse carried frames."""

    def __post_init__(self) -> None:
        if self.frame_ids is None:
            self.frame_ids = np.arange(len(self.log_times_ns), dtype=np.int64)
        if not self.files:
            self.files, self.file_sizes = (self.path,), (self.file_size,)

    def locate(self, offset: int) -> tuple[str, int, int]:
        """(file, offset in that file, k) of a global byte offset."""
        start = 0
        for k, size in enumerate(self.file_sizes):
            if offset < start + size or k == len(self.file_sizes) - 1:
                return self.files[k], offset - start, k
            start += size
        raise AssertionError("unreachable")

    def __len__(self) -> int:
        return int(self.log_times_ns.shape[0])

    def window(self, first: int, last: int) -> CameraLog:
        """The scan of frames ``first..last`` only (``base = first``; the pose samples, which
        frames already got, are left out): what a worker needs to read them, a few kB to send
        where the whole scan of a long log is megabytes."""
        a, b = first - self.base, last - self.base + 1
        return replace(
            self,
            log_times_ns=self.log_times_ns[a:b],
            stamps_ns=self.stamps_ns[a:b],
            pose_times_ns=self.pose_times_ns[:0],
            poses=self.poses[:0],
            damage=[],
            frame_offsets=self.frame_offsets[a:b],
            frame_slots=self.frame_slots[a:b],
            frame_ids=self.frame_ids[a:b],
            base=first,
            tf=[],
        )

    def carry(self) -> CameraLog:
        """This scan with the bytes of every chunk (or message record) its frames are in, read
        from the file now: what a Ray task on another node needs to read the frames without the
        file. A record that runs past the end of the file is carried as far as the file goes,
        so that reading it fails there as it would here."""
        carried = {}
        with _Parts(self) as o:
            for off in np.unique(self.frame_offsets).tolist():
                carried[off] = record_bytes(o, off, o.end_of(off))
        return replace(self, carried=carried)


@dataclass
class FramePayload:
    """One frame from :func:`read_frames`. ``rgb``: (H, W, 3) uint8 or None when it failed to
    decode (then ``error`` says why, naming topic and log time). ``encoded``/``encoded_format``:
    the original compressed bytes and "jpeg"/"png" for a CompressedImage, else None.
    ``message``: the message's serialized bytes as logged (None when its chunk is unreadable), so
    a tool can copy the camera topic into another log unchanged."""

    index: int
    stamp_ns: int
    rgb: np.ndarray | None
    encoded: bytes | None
    encoded_format: str | None
    error: str | None
    message: bytes | None = None


# ------------------------------------------------------------------------------------------------
# Opening and topics


class _Carried:
    """The carried records of a :class:`CameraLog` as the file :func:`read_container` reads:
    ``seek`` to a record's offset, then ``read`` on through that record only."""

    def __init__(self, log: CameraLog):
        self.path, self.size, self.records = log.path, log.file_size, log.carried
        self.f, self._data, self._pos = self, b"", 0
        self._log = log

    def end_of(self, offset: int) -> int:
        """Global offset where the file holding ``offset`` ends."""
        _, local, k = self._log.locate(offset)
        return offset - local + self._log.file_sizes[k]

    def seek(self, offset: int) -> None:
        if offset not in self.records:
            raise IngestError(
                f"{self.path}: byte {offset} was not carried with this chunk of the scan"
            )
        self._data, self._pos = self.records[offset], 0

    def read(self, n: int) -> bytes:
        out = self._data[self._pos : self._pos + n]
        self._pos += len(out)
        return out

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        pass


class _Opened:
    def __init__(self, path: str):
        self.path = path
        try:
            self.f = open(path, "rb")
        except OSError as exc:
            raise IngestError(f"{path}: cannot open the MCAP file ({exc.strerror})") from exc
        self.size = os.fstat(self.f.fileno()).st_size
        if self.f.read(len(MAGIC)) != MAGIC:
            self.f.close()
            raise IngestError(
                f"{path}: not an MCAP file (it does not start with the MCAP magic bytes); check the path"
            )

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.f.close()


class _Parts:
    """The files of a (possibly split) log read as one: ``seek`` to a global offset, ``read``
    on, never past the end of the file that offset is in. Refuses a file whose size changed
    since the scan (its offsets would no longer be the scan's)."""

    def __init__(self, log: CameraLog):
        self._log, self._open, self._k, self._local = log, {}, 0, 0

    def _file(self, k: int):
        if k not in self._open:
            path, size = self._log.files[k], self._log.file_sizes[k]
            o = _Opened(path)
            if o.size != size:
                o.f.close()
                raise IngestError(
                    f"{path}: the file is {o.size} bytes but was {size} when scanned; it changed since the scan, scan it again"
                )
            self._open[k] = o
        return self._open[k].f

    def end_of(self, offset: int) -> int:
        _, local, k = self._log.locate(offset)
        return offset - local + self._log.file_sizes[k]

    def seek(self, offset: int) -> None:
        _, self._local, self._k = self._log.locate(offset)
        self._file(self._k).seek(self._local)

    def read(self, n: int) -> bytes:
        f = self._file(self._k)
        n = max(0, min(n, self._log.file_sizes[self._k] - self._local))
        out = f.read(n)
        self._local += len(out)
        return out

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        for o in self._open.values():
            o.f.close()


def _schema_of(schemas: dict[int, Schema], channel) -> Schema | None:
    return schemas.get(channel.schema_id) if channel.schema_id else None


def _topic_line(topics: list[TopicInfo]) -> str:
    return (
        ", ".join(
            f"{t.topic} ({t.schema_name or 'no schema'}, {t.message_encoding})" for t in topics
        )
        or "none"
    )


def list_topics(path: str | os.PathLike, files=None) -> list[TopicInfo]:
    """Topics of an MCAP file (or of the ``files`` of a split recording, counts added up),
    from each file's summary when present, else by streaming the file (a damaged file is read
    up to the damage and its counts are reported as None)."""
    merged: dict[str, TopicInfo] = {}
    for part in [os.fspath(f) for f in files] if files else [os.fspath(path)]:
        for t in _list_file_topics(part):
            have = merged.get(t.topic)
            if have is None:
                merged[t.topic] = t
            elif have.message_count is not None:
                have.message_count = (
                    None if t.message_count is None else have.message_count + t.message_count
                )
    return list(merged.values())


def _list_file_topics(path: str) -> list[TopicInfo]:
    with _Opened(path) as o:
        summary, _ = read_summary(o.f, o.size)
        if summary is not None and summary.channels:
            stats = summary.statistics
            per_channel = dict(stats.channel_message_counts) if stats is not None else None
            return _topic_infos(summary.channels, summary.schemas, per_channel)
        state = StreamState()
        counts: dict[int, int] | None = defaultdict(int)
        for ev in walk_stream(o.f, o.size, state):
            if isinstance(ev, Damage):
                counts = None
            elif counts is not None:
                counts[ev.message.channel_id] += 1
        return _topic_infos(state.channels, state.schemas, counts)


def _topic_infos(channels, schemas, counts: dict[int, int] | None) -> list[TopicInfo]:
    out: dict[str, TopicInfo] = {}
    for cid, ch in channels.items():
        schema = _schema_of(schemas, ch)
        n = None if counts is None else int(counts.get(cid, 0))
        if ch.topic in out:  # several channels on one topic: add their counts
            info = out[ch.topic]
            info.message_count = (
                None if info.message_count is None or n is None else info.message_count + n
            )
            continue
        name = schema.name if schema else ""
        out[ch.topic] = TopicInfo(
            ch.topic,
            name,
            schema.encoding if schema else "",
            ch.message_encoding,
            n,
            role_of(name, ch.message_encoding),
        )
    return list(out.values())


def _choose_camera(path: str, topics: list[TopicInfo], camera_topic: str | None) -> str:
    images = [t for t in topics if t.role == "image"]
    if camera_topic is not None:
        match = [t for t in topics if t.topic == camera_topic]
        if not match:
            raise McapTopicError(
                f"{path}: camera topic {camera_topic!r} is not in the file; image topics: {_topic_line(images)}; all topics: {_topic_line(topics)}"
            )
        if match[0].role != "image":
            raise McapTopicError(
                f"{path}: topic {camera_topic!r} has schema {match[0].schema_name!r} ({match[0].message_encoding}), which is not an image schema "
                f"({', '.join(IMAGE_SCHEMAS)}); image topics: {_topic_line(images)}"
            )
        return camera_topic
    if len(images) == 1:
        return images[0].topic
    if not images:
        raise McapTopicError(
            f"{path}: no camera topic: no topic has an image schema ({', '.join(IMAGE_SCHEMAS)}). "
            f"Topics: {_topic_line(topics)}. Record or convert the images to one of these schemas."
        )
    raise McapTopicError(
        f"{path}: {len(images)} camera topics: {_topic_line(images)}; pass --camera-topic to choose one"
    )


# ------------------------------------------------------------------------------------------------
# Scan


def _describe(d: Damage, camera_ids: set[int], camera_topic: str | None) -> str:
    text = f"{'record' if d.fatal else 'chunk'} at {d.place()}: {d.what}"
    if d.fatal:
        return text + "; nothing after it could be read"
    if d.lost:
        total = sum(d.lost.values())
        cam = sum(n for cid, n in d.lost.items() if cid in camera_ids)
        on = f" ({cam} on {camera_topic})" if camera_topic else ""
        return text + f", {total} messages lost{on}"
    return text + ", an unknown number of messages lost"


class _Collector:
    """Per-topic results of the pass over every file (the camera topic may only be known at the
    end). Containers are global offsets; channels are keyed ``k << 16 | channel id``."""

    def __init__(self, camera_topic: str | None, pose_topic: str | None):
        self.camera_topic, self.pose_topic = camera_topic, pose_topic
        self.parser = MessageParser()
        self.frames: dict[str, list[tuple[int, int, int, int]]] = defaultdict(
            list
        )  # log, container, slot, stamp
        self.frame_channels: dict[str, dict[int, tuple[Schema, str]]] = defaultdict(dict)
        self.frame_ids: dict[str, str] = {}  # camera topic -> header frame_id of its first frame
        self.poses: dict[str, list[tuple[int, np.ndarray]]] = defaultdict(list)
        self.pose_frames: dict[str, str] = {}  # pose topic -> child_frame_id (Odometry)
        self.calib: dict[str, object] = {}  # calibration topic -> its first message
        self.tf: list = []
        self.errors: dict[str, list[tuple[int, int, str]]] = defaultdict(
            list
        )  # log time, container, why
        self.unknown_channel = 0
        self._roles: dict[int, tuple[str | None, str, Schema | None, str]] = {}

    def add(self, item: Item, channels, schemas, k: int = 0, base: int = 0) -> None:
        msg: Message = item.message
        key = k << 16 | msg.channel_id
        if key not in self._roles:
            ch = channels.get(msg.channel_id)
            if ch is None:
                self.unknown_channel += 1
                return
            schema = _schema_of(schemas, ch)
            role = role_of(schema.name if schema else None, ch.message_encoding)
            self._roles[key] = (role, ch.topic, schema, ch.message_encoding)
        role, topic, schema, enc = self._roles[key]
        if role is None:
            return
        if role == "image" and self.camera_topic not in (None, topic):
            return
        if role == "pose" and self.pose_topic not in (None, topic):
            return
        if role == "calibration" and topic in self.calib:
            return
        container = base + item.container
        try:
            obj = self.parser.parse(schema, enc, msg.data)
            if role == "image":
                self.frames[topic].append(
                    (msg.log_time, container, item.slot, stamp_of(obj, msg.log_time))
                )
                self.frame_channels[topic][key] = (schema, enc)
                if topic not in self.frame_ids:
                    self.frame_ids[topic] = _frame_id_of(obj)
            elif role == "pose":
                self.poses[topic].append((stamp_of(obj, msg.log_time), pose_of(schema.name, obj)))
                if topic not in self.pose_frames:
                    self.pose_frames[topic] = str(getattr(obj, "child_frame_id", "") or "")
            elif role == "tf":
                from ingest.tf import transforms_of

                self.tf.extend(transforms_of(obj, static=topic.endswith("tf_static")))
            else:
                self.calib[topic] = obj
        except Exception as exc:  # protobuf DecodeError, CDR reader errors, a bad quaternion
            self.errors[topic].append((msg.log_time, container, f"{type(exc).__name__}: {exc}"))


def _frame_id_of(msg) -> str | None:
    """The header frame_id of an image message (protobuf ``frame_id``, ROS ``header.frame_id``),
    without ROS 1's leading slash; None when empty."""
    name = getattr(msg, "frame_id", None)
    if name is None:
        name = getattr(getattr(msg, "header", None), "frame_id", None)
    name = str(name or "").lstrip("/")
    return name or None


@dataclass
class _Part:
    """What the pass over one file of a recording found besides the collected messages."""

    path: str
    size: int
    indexed: bool
    channels: dict
    schemas: dict
    damages: list[Damage]


def scan_camera_log(
    path: str | os.PathLike,
    camera_topic: str | None = None,
    pose_topic: str | None = None,
    salvage: bool = False,
    *,
    body_to_optical: bool = False,
    files=None,
    tf_only: bool = False,
) -> CameraLog:
    """One pass over an MCAP camera log (message headers only, no pixel decoding).

    ``tf_only``: read the TF tree (and topics) of a recording that may have no camera (for
    ``--list-topics``): the log returned has no frames and ``camera_topic`` "".

    ``files``: the MCAP files of a split recording (a rosbag2 folder, ``path``), in order; they
    are read as one log, messages merged by log time; damage is named by the file it is in.
    ``camera_topic`` None picks the only image topic (several or none: :class:`McapTopicError`
    listing the topics). ``pose_topic`` None uses the only pose topic if there is exactly one,
    else no poses. Pose messages are taken as camera-optical-to-world poses (KITTI axes); pass
    ``body_to_optical=True`` when they are ROS body / camera_link poses (x forward, y left,
    z up): they are then right-multiplied by :data:`ingest.mcap.poses.R_BODY_OPTICAL`. Every
    /tf and /tf_static transform is collected into ``CameraLog.tf`` (see :mod:`ingest.tf`).
    See the module docstring for ``salvage``.
    """
    path = os.fspath(path)
    paths = [os.fspath(f) for f in files] if files else [path]
    damage = _DamageText(path, salvage)
    chosen = _camera_from_summaries(path, paths, camera_topic, tf_only)
    if tf_only:
        camera_topic = "\0no camera"  # a topic name no channel has
    coll = _Collector(chosen or camera_topic, pose_topic)
    parts: list[_Part] = []
    base = 0
    for k, part in enumerate(paths):
        parts.append(_scan_part(part, k, base, coll, salvage, damage.hit, chosen))
        base += parts[-1].size
    all_topics = _merge_infos([i for p in parts for i in _topic_infos(p.channels, p.schemas, None)])
    if tf_only:
        return _empty_log(path, "", paths, parts, damage=damage.texts, tf=coll.tf)
    if chosen is None:
        chosen = _choose_camera(path, all_topics, camera_topic)
    locate = _empty_log(path, chosen, paths, parts).locate
    _note_camera_damage(damage, parts, coll, chosen, locate)
    chosen_pose = _choose_pose(path, all_topics, pose_topic)
    _note_pose_damage(damage, coll, all_topics, chosen_pose, locate)
    pose_times, pose_mats = _pose_arrays(coll.poses.get(chosen_pose, []) if chosen_pose else [])
    if body_to_optical and len(pose_mats):
        pose_mats = _body_to_optical(pose_mats)
    calibration = _pick_calibration(chosen, coll.calib)
    arr, ids = _frame_table(coll.frames.get(chosen, []), parts, chosen)
    return CameraLog(
        path=path,
        camera_topic=chosen,
        schema_name=next(t.schema_name for t in all_topics if t.topic == chosen),
        log_times_ns=arr[:, 0].copy(),
        stamps_ns=arr[:, 3].copy(),
        intrinsics=calibration.intrinsics if calibration is not None else None,
        calibration_size=calibration.size if calibration is not None else None,
        pose_topic=chosen_pose,
        pose_times_ns=pose_times,
        poses=pose_mats,
        damage=damage.texts,
        indexed=all(p.indexed for p in parts),
        frame_offsets=arr[:, 1].copy(),
        frame_slots=arr[:, 2].astype(np.int32),
        frame_ids=ids,
        camera_channels=dict(coll.frame_channels.get(chosen, {})),
        file_size=sum(p.size for p in parts),
        files=tuple(paths),
        file_sizes=tuple(p.size for p in parts),
        camera_frame=coll.frame_ids.get(chosen),
        pose_frame=coll.pose_frames.get(chosen_pose) or None if chosen_pose else None,
        tf=coll.tf,
        calibration=calibration,
    )


class _DamageText:
    """What a scan found wrong, in the order found, each text naming its file when that is not
    the recording's ``path``. Without ``salvage``, :meth:`hit` raises instead."""

    def __init__(self, path: str, salvage: bool):
        self.path, self.salvage = path, salvage
        self.texts: list[str] = []

    def hit(self, where: str, text: str) -> None:
        """Damage that stops a scan without ``--salvage``: McapDamageError, else noted."""
        if not self.salvage:
            raise McapDamageError(f"{where}: {text}. {_SALVAGE_HINT}.")
        self.note(where, text)

    def note(self, where: str, text: str) -> None:
        self.texts.append(text if where == self.path else f"{where}: {text}")


def _camera_from_summaries(path: str, paths: list[str], camera_topic, tf_only: bool):
    """The camera topic chosen up front from the files' summaries when every file has one, so
    the pass collects that topic only; None: chosen after the pass (or ``tf_only``: none)."""
    infos = []
    for part in paths:
        with _Opened(part) as o:
            summary, _ = read_summary(o.f, o.size)
        if summary is None or not summary.channels:
            return None
        infos += _topic_infos(summary.channels, summary.schemas, None)
    return None if tf_only else _choose_camera(path, _merge_infos(infos), camera_topic)


def _empty_log(path: str, camera_topic: str, paths: list[str], parts, **kw) -> CameraLog:
    """A log of the recording's files without frames or poses: what a ``tf_only`` scan
    returns, and what places a global offset in its file (:meth:`CameraLog.locate`)."""
    return CameraLog(
        path,
        camera_topic,
        "",
        np.zeros(0, np.int64),
        np.zeros(0, np.int64),
        None,
        None,
        None,
        np.zeros(0, np.int64),
        np.zeros((0, 4, 4)),
        files=tuple(paths),
        file_sizes=tuple(p.size for p in parts),
        **kw,
    )


def _note_camera_damage(damage: _DamageText, parts, coll: _Collector, chosen: str, locate):
    """The skipped chunks (named with what they held of the camera topic), messages of lost
    channels and camera messages that do not parse, in that order."""
    for p in parts:
        ids = {cid for cid, ch in p.channels.items() if ch.topic == chosen}
        for d in p.damages:
            damage.note(p.path, _describe(d, ids, chosen))
    if coll.unknown_channel:
        damage.hit(
            damage.path,
            f"{coll.unknown_channel} messages refer to channels whose Channel record was lost (in a damaged part of the file)",
        )
    for t, container, why in coll.errors.get(chosen, []):
        where, local, _ = locate(container)
        damage.hit(
            where,
            f"message on {chosen} at log time {t} ns (record at byte {local}) does not parse ({why}); the frame is skipped",
        )


def _choose_pose(path, topics: list[TopicInfo], pose_topic: str | None) -> str | None:
    """The pose topic: ``pose_topic`` (:class:`McapTopicError` unless it is one of the
    recording's pose topics), else the only pose topic, else None."""
    pose_topics = [t.topic for t in topics if t.role == "pose"]
    if pose_topic is not None:
        if pose_topic not in pose_topics:
            raise McapTopicError(
                f"{path}: pose topic {pose_topic!r} is not a pose topic of the file; pose topics: {', '.join(pose_topics) or 'none'}; all topics: {_topic_line(topics)}"
            )
        return pose_topic
    return pose_topics[0] if len(pose_topics) == 1 else None


def _note_pose_damage(damage: _DamageText, coll: _Collector, topics, chosen_pose, locate):
    """Pose messages (of the chosen pose topic) and TF messages that do not parse."""
    bad_topics = [chosen_pose] if chosen_pose else []
    bad_topics += [t.topic for t in topics if t.role == "tf"]
    for topic in bad_topics:
        for t, container, why in coll.errors.get(topic, []):
            where, local, _ = locate(container)
            damage.hit(
                where,
                f"{'pose' if topic == chosen_pose else 'TF'} message on {topic} at log time {t} ns (record at byte {local}) does not parse or is not a pose ({why}); it is skipped",
            )


def _pose_arrays(samples: list[tuple[int, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """(stamps (M,) int64 ns, poses (M, 4, 4) float64) of (stamp, 4x4 pose) samples, sorted by
    stamp (samples at one stamp keep their order)."""
    ordered = sorted(samples, key=lambda p: p[0])
    times = np.array([p[0] for p in ordered], dtype=np.int64)
    return times, np.array([p[1] for p in ordered], dtype=np.float64).reshape(-1, 4, 4)


def _frame_table(entries, parts, chosen: str) -> tuple[np.ndarray, np.ndarray]:
    """(frames (N, 4) int64: log time, container, slot, stamp; frame ids (N,) int64) of the
    camera topic's ``entries`` in log order: log time, then place in the file."""
    camera_keys = {
        k << 16 | cid
        for k, p in enumerate(parts)
        for cid, ch in p.channels.items()
        if ch.topic == chosen
    }
    # Frames a salvage skipped, where the chunk's message index says how many (they keep their
    # place, so the frames after a lost chunk keep the numbers an intact log gives them).
    lost = []
    part_base = 0
    for k, p in enumerate(parts):
        lost += [
            (d.start_time, part_base + d.offset, -1, 0)
            for d in p.damages
            if d.lost and d.start_time is not None
            for cid, n in d.lost.items()
            if (k << 16 | cid) in camera_keys
            for _ in range(n)
        ]
        part_base += p.size
    arr = np.array(entries + lost, dtype=np.int64).reshape(-1, 4)
    order = np.lexsort((arr[:, 2], arr[:, 1], arr[:, 0])) if len(arr) else np.zeros(0, np.int64)
    arr = arr[order]
    ids = np.arange(len(arr), dtype=np.int64)
    kept = arr[:, 2] >= 0
    return arr[kept], ids[kept]


def _merge_infos(infos: list[TopicInfo]) -> list[TopicInfo]:
    """One TopicInfo per topic (the first seen) from the topics of several files."""
    out: dict[str, TopicInfo] = {}
    for t in infos:
        out.setdefault(t.topic, t)
    return list(out.values())


def _scan_part(path: str, k: int, base: int, coll: _Collector, salvage: bool, hit, chosen):
    """The pass over file ``k`` of a recording (global offsets start at ``base``)."""
    damages: list[Damage] = []
    with _Opened(path) as o:
        summary, problem = read_summary(o.f, o.size)
        if problem and problem != "no footer":
            hit(path, f"{problem}; the file was read front to back instead")
        indexed = summary is not None and bool(summary.chunk_indexes)
        state = StreamState()
        if indexed:
            walk, channels, schemas = (
                walk_indexed(o.f, summary, o.size),
                summary.channels,
                summary.schemas,
            )
        else:
            walk, channels, schemas = walk_stream(o.f, o.size, state), state.channels, state.schemas
        for ev in walk:
            if isinstance(ev, Damage):
                if not salvage:
                    ids = {cid for cid, ch in channels.items() if ch.topic == chosen}
                    hit(path, _describe(ev, ids, chosen))
                damages.append(ev)
            else:
                coll.add(ev, channels, schemas, k, base)
        if not indexed and not state.reached_footer and not damages:
            hit(path, f"file ends at byte {o.size} without an MCAP footer: the file is truncated")
        elif problem == "no footer" and state.reached_footer:
            hit(
                path,
                f"file ends at byte {o.size} without the closing magic after the footer: the file is truncated (no messages lost)",
            )
        return _Part(path, o.size, indexed, dict(channels), dict(schemas), damages)


def _pick_calibration(camera_topic: str, calib: dict[str, object]):
    """The camera's calibration (:class:`ingest.calibration.CalibrationResult`): the only
    calibration topic, else the one in the camera topic's namespace; None when neither."""
    from ingest.calibration import camera_from_calibration

    topic = None
    if len(calib) == 1:
        topic = next(iter(calib))
    else:
        ns = camera_topic.rsplit("/", 1)[0] + "/"
        # A compressed transport's topic (/camera/image_raw/compressed) lives one level deeper
        # than its camera_info (/camera/camera_info): look in the parent namespace too.
        for prefix in (ns, ns.rsplit("/", 2)[0] + "/"):
            near = [t for t in calib if t.startswith(prefix)]
            if len(near) == 1:
                topic = near[0]
                break
    if topic is None:
        return None
    return camera_from_calibration(calib[topic], camera_topic)


# ------------------------------------------------------------------------------------------------
# Frames


def read_frames(
    log: CameraLog, first: int, last: int, salvage: bool = False, rgb: bool = True
) -> Iterator[FramePayload]:
    """Decoded frames ``first..last`` (inclusive scan indices), in order.

    ``rgb=False``: compressed frames' pixels stay in BGR order (see :func:`decode_image`).

    Seeks straight to the chunk (or message record) the scan recorded for each frame, for indexed
    and unindexed files alike, so a worker needs only the CameraLog. A frame whose payload does
    not decode comes back with ``rgb=None`` and ``error`` set (whatever ``salvage``). A chunk
    that is now unreadable raises :class:`McapDamageError`, or with ``salvage=True`` yields its
    frames with ``error`` set. A file whose size changed since the scan raises IngestError.
    """
    n, base = len(log), log.base
    if not (base <= first <= last < base + n):
        raise IngestError(
            f"{log.path}: frames {first}..{last} requested, but the scan of {log.camera_topic} has frames {base}..{base + n - 1}"
        )
    parser = MessageParser()
    cache: dict[int, dict[int, Message] | ChunkDamage] = {}
    with _Carried(log) if log.carried is not None else _Parts(log) as o:
        if log.carried is not None and o.size != log.file_size:
            raise IngestError(
                f"{log.path}: the file is {o.size} bytes but was {log.file_size} when scanned; it changed since the scan, scan it again"
            )
        for i in range(first, last + 1):
            k = i - base
            off, slot, t = (
                int(log.frame_offsets[k]),
                int(log.frame_slots[k]),
                int(log.log_times_ns[k]),
            )
            stamp = int(log.stamps_ns[k])
            where = f"{log.camera_topic} at log time {t} ns"
            file, local, part = log.locate(off)
            recs = cache.get(off)
            if recs is None:
                try:
                    recs = {
                        s: r
                        for s, r in enumerate(read_container(o, off, o.end_of(off)))
                        if isinstance(r, Message)
                    }
                except ChunkDamage as d:
                    recs = d
                if (
                    len(cache) >= 4
                ):  # frames come in log order: older chunks are rarely needed again
                    cache.pop(next(iter(cache)))
                cache[off] = recs
            if isinstance(recs, ChunkDamage):
                text = f"chunk at byte {local}: {recs.what}"
                if not salvage:
                    raise McapDamageError(f"{file}: {text} (frame {i}, {where}). {_SALVAGE_HINT}.")
                yield FramePayload(i, stamp, None, None, None, f"{where}: {text}")
                continue
            msg = recs.get(slot)
            key = part << 16 | msg.channel_id if msg is not None else None
            if msg is None or msg.log_time != t or key not in log.camera_channels:
                raise IngestError(
                    f"{file}: record {slot} of the chunk at byte {local} is not frame {i} ({where}) found by the scan; the file changed since the scan, scan it again"
                )
            schema, enc = log.camera_channels[key]
            parse = functools.partial(parser.parse, schema, enc, msg.data)
            yield _decoded_payload(i, stamp, where, parse, schema.name, rgb, msg.data)


def _decoded_payload(index, stamp, where, parse, schema_name, rgb, message) -> FramePayload:
    """Frame ``index`` from its message: ``parse()`` gives the message object, whose pixels are
    decoded (see :func:`decode_image`); a message that does not parse or decode gives the
    payload with ``rgb`` None and ``error`` saying why (``where``: topic and log time). The one
    decoding step of :func:`read_frames` and :func:`ingest.rosbag.reader.read_bag_frames`."""
    try:
        obj = parse()
    except Exception as exc:  # protobuf DecodeError, CDR reader errors
        error = f"{where}: message does not parse ({type(exc).__name__}: {exc})"
        return FramePayload(index, stamp, None, None, None, error, message)
    try:
        pixels, encoded, fmt = decode_image(schema_name, obj, rgb)
    except PixelDecodeError as exc:
        return FramePayload(index, stamp, None, None, None, f"{where}: {exc}", message)
    return FramePayload(index, stamp, pixels, encoded, fmt, None, message)


def read_metadata(path: str | os.PathLike, name: str = "sequence") -> dict:
    """The log's MCAP Metadata record called ``name`` as a dict, each value JSON-decoded where
    it is JSON (the synthetic world writes its draw there); {} when there is none, or when the
    file is too damaged for the library's reader (the frames may still be salvaged)."""
    import json

    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    out: dict = {}
    try:
        with open(path, "rb") as f:
            for record in make_reader(f).iter_metadata():
                if record.name != name:
                    continue
                for key, value in record.metadata.items():
                    try:
                        out[key] = json.loads(value)
                    except ValueError:
                        out[key] = value
    except (McapError, OSError, ValueError, EOFError):
        return {}
    return out
