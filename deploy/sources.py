"""Frame sources for ``deploy infer``: a KITTI sequence folder, an MCAP log or a store sequence.

Each source is opened once (validated, indexed: per-frame numbers, stamps and ground truth, a
few bytes per frame) and then streams its frames in order, decoding one at a time, so memory
stays flat for any log length. A frame whose image cannot be read or decoded comes out with
``rgb=None`` and ``error`` naming file / topic and log time; the caller reports and skips it.

KITTI cameras: ``image_2`` (colour) by default, or the only camera folder a sequence has, or
``camera``; the path may also be the camera folder itself (``sequences/00/image_0``). Frames of
KITTI's grayscale cameras (``image_0`` / ``image_1``, 8-bit single channel) are decoded with the
channel repeated into R, G and B, as the model takes RGB; the source's ``notes`` say so.

Ground truth (``gt``: camera-to-world 4x4, KITTI camera axes, metres) comes from the KITTI
``poses/NN.txt`` two levels above the sequence folder, the MCAP's pose topic (interpolated to
each frame stamp, as ``ingest mcap`` does) or the store's pose column; NaN where unknown.

Camera (``intrinsics``): the KITTI folder's calib.txt, the MCAP's calibration topic
(CameraCalibration / CameraInfo) or the store's manifest; None where the source has none
(``deploy infer --fov`` then supplies it).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from core.camera import CameraError, Pinhole
from core.errors import PoseConvGRUError


class SourceError(PoseConvGRUError):
    """The source cannot be opened as a KITTI sequence, an MCAP log or a store sequence."""


@dataclass
class Frame:
    """One frame of a source, in order. ``pos``: its position (0..N-1, the row of
    ``Source.gt``); ``index``: its number in the source (differs after a salvaged MCAP gap)."""

    pos: int
    index: int
    stamp_ns: int
    rgb: np.ndarray | None
    error: str | None = None
    message: bytes | None = None
    """MCAP sources: the camera message's bytes as logged (copied to ``--mcap-out``)."""


@dataclass
class Source:
    """An opened source. ``gt``: (N, 4, 4) per frame (NaN rows where unknown)."""

    kind: str
    path: str
    name: str
    num_frames: int
    gt: np.ndarray
    camera_topic: str | None = None
    camera_schema: object | None = None
    """MCAP: (mcap Schema, message encoding) of the camera channel, to copy it through."""
    intrinsics: Pinhole | None = None
    """The source's camera (pixels at its stated size; frames of another size of the same
    aspect get it scaled), or None when the source has no calibration."""
    notes: list[str] = field(default_factory=list)
    _frames: object = None

    @property
    def has_gt(self) -> bool:
        return bool(np.isfinite(self.gt).all(axis=(1, 2)).sum() >= 2)

    def frames(self) -> Iterator[Frame]:
        return self._frames()


def open_source(
    path: str | Path,
    *,
    sequence: str | None = None,
    camera_topic: str | None = None,
    pose_topic: str | None = None,
    camera: str | None = None,
    frames: dict | None = None,
) -> Source:
    """Open ``path`` by what it is: ``*.mcap`` -> MCAP log; a rosbag2 folder (MCAP or sqlite3
    storage) or a ROS 1 ``*.bag`` -> that recording (``frames``: ``world_frame``,
    ``camera_frame``, ``pose_frame`` for the TF tree, as ``ingest mcap`` takes them); a directory with ``manifest.json`` ->
    store (``sequence`` names the sequence, required when it holds several); a directory with
    a camera folder (``camera``, default image_2 or the only one there) -> KITTI sequence
    folder; a KITTI camera folder itself (``.../sequences/NN/image_0``); a KITTI root -> its
    ``sequence``."""
    p = Path(path)
    if p.suffix in (".mcap", ".bag") or _is_bag_folder(p):
        return _recording(p, camera_topic, pose_topic, frames or {})
    if "://" in str(path) or (p / "manifest.json").is_file():
        return _store(str(path), sequence)
    if p.name.startswith("image_") and (p.parent / "times.txt").is_file():
        if camera not in (None, p.name):
            raise SourceError(f"{p}: the {p.name} camera folder, but --camera {camera} was given")
        return _kitti(p.parent.parent.parent, p.parent.name, p.name)
    if (p / (cam := camera or _camera_folder(p))).is_dir():
        return _kitti(p.parent.parent, p.name, cam)
    if (p / "sequences").is_dir():
        if not sequence:
            raise SourceError(f"{p}: a KITTI root; name the sequence with --sequence NN")
        return _kitti(p, sequence, camera or _camera_folder(p / "sequences" / sequence))
    if not p.exists():
        raise SourceError(f"{p}: no such file or directory")
    raise SourceError(
        f"{p}: not an MCAP log (*.mcap), a clip store (manifest.json) or a KITTI sequence folder "
        f"({cam}/*.png)"
    )


def _camera_folder(seq: Path) -> str:
    """The camera of a KITTI sequence folder when none is named: image_2 (left colour) if it is
    there, else the only camera folder it has (a ``data_odometry_gray`` download: image_0)."""
    from ingest.kitti import CAMERAS

    found = [c for c in CAMERAS if (seq / c).is_dir()]
    return "image_2" if "image_2" in found or len(found) != 1 else found[0]


def _kitti(root: Path, name: str, camera: str) -> Source:
    from ingest.errors import IngestError
    from ingest.kitti import is_grayscale_png, open_sequence, read_frame

    try:
        seq = open_sequence(root, name, camera, require_calib=False)  # None: infer asks --fov
    except IngestError as exc:
        raise SourceError(str(exc)) from None
    intrinsics = None
    if seq.intrinsics() is not None:
        intrinsics = _kitti_camera(seq)
    gt = seq.poses if seq.poses is not None else np.full((len(seq), 4, 4), np.nan)
    stamps = np.round(seq.times_s * 1e9).astype(np.int64)
    notes = []
    try:
        with open(seq.image_paths[0], "rb") as f:
            gray = is_grayscale_png(f.read(64))
    except OSError:
        gray = False  # the frame loop reports an unreadable frame, naming it
    if gray:
        notes.append(
            f"{camera}: grayscale frames; each is repeated into R, G and B (the model takes RGB "
            "input: a model trained on colour sees gray frames it was not trained on)"
        )

    def frames() -> Iterator[Frame]:
        for i, path in enumerate(seq.image_paths):
            try:
                _, rgb = read_frame(path)
            except IngestError as exc:
                yield Frame(i, i, int(stamps[i]), None, str(exc))
                continue
            yield Frame(i, i, int(stamps[i]), rgb)

    return Source(
        "kitti",
        str(root / "sequences" / name),
        name,
        len(seq),
        gt,
        intrinsics=intrinsics,
        notes=notes,
        _frames=frames,
    )


def _kitti_camera(seq) -> Pinhole:
    """calib.txt's camera at the size of the sequence's frames (the first that decodes: an
    undecodable frame is skipped and reported later, not a reason to refuse the folder)."""
    from ingest.errors import IngestError
    from ingest.kitti import read_frame
    from ingest.source_camera import kitti_camera

    for path in seq.image_paths:
        try:
            h, w = read_frame(path, rgb=False)[1].shape[:2]
        except IngestError:
            continue
        try:
            return kitti_camera(seq, (w, h))
        except IngestError as exc:
            raise SourceError(str(exc)) from None
    raise SourceError(f"{seq.image_paths[0].parent}: no frame decodes")


def _is_bag_folder(p: Path) -> bool:
    from ingest.rosbag.metadata import is_bag_folder

    return is_bag_folder(p) and not (p / "manifest.json").is_file()


def _recording(p: Path, camera_topic, pose_topic, frames: dict) -> Source:
    """An MCAP log, rosbag2 folder or ROS 1 bag, read by the same layer as ``ingest``."""
    from ingest.errors import IngestError
    from ingest.from_mcap import McapOptions, sequence_name_for
    from ingest.recording import (
        KINDS,
        PoseOptions,
        camera_poses,
        find_recording,
        read_log_frames,
        scan_recording,
    )

    try:
        rec = find_recording(p, KINDS, "deploy infer")
        log = scan_recording(rec, camera_topic, pose_topic, salvage=True)
        n = len(log)
        if n == 0:
            raise SourceError(f"{p}: camera topic {log.camera_topic} has no messages")
        gap_ns = int(McapOptions.max_pose_gap_s * 1e9)  # as `ingest mcap` interpolates them
        opts = PoseOptions(pose_topic_given=pose_topic is not None, max_gap_ns=gap_ns, **frames)
        gt, _, notes = camera_poses(log, opts)
    except IngestError as exc:
        raise SourceError(str(exc)) from None
    # (Schema, message encoding) of the camera channel, to copy it into --mcap-out unchanged
    camera_schema = next(iter(log.camera_channels.values()), None)
    intrinsics = _mcap_camera(log) if log.intrinsics is not None else None

    def frames_() -> Iterator[Frame]:
        for fp in read_log_frames(log, 0, n - 1, salvage=True):
            k = fp.index
            yield Frame(k, int(log.frame_ids[k]), fp.stamp_ns, fp.rgb, fp.error, fp.message)

    return Source(
        "mcap" if rec.backend == "mcap" else "rosbag",
        str(p),
        sequence_name_for(Path(rec.stem)),
        n,
        gt,
        camera_topic=log.camera_topic,
        camera_schema=camera_schema,
        intrinsics=intrinsics,
        notes=list(log.damage) + notes,
        _frames=frames_,
    )


def _mcap_camera(log) -> Pinhole:
    """The calibration of a recording at its stated size (else the first decodable frame's)."""
    from ingest.errors import IngestError
    from ingest.recording import read_log_frames as read_frames
    from ingest.source_camera import recording_camera

    size = log.calibration_size
    if size is None:
        size = next(
            (
                (p.rgb.shape[1], p.rgb.shape[0])
                for p in read_frames(log, 0, len(log) - 1, salvage=True)
                if p.rgb is not None
            ),
            None,
        )
        if size is None:
            raise SourceError(f"{log.path}: no image of {log.camera_topic} decodes")
    try:
        return recording_camera(log, size)
    except IngestError as exc:
        raise SourceError(str(exc)) from None


def _store(uri: str, sequence: str | None) -> Source:
    from core.errors import StoreError
    from core.store import ClipStore

    try:
        store = ClipStore.open(uri)
    except StoreError as exc:
        raise SourceError(str(exc)) from None
    names = store.sequences
    if sequence is None:
        if len(names) != 1:
            raise SourceError(f"{uri}: a store of sequences {names}; name one with --sequence")
        sequence = names[0]
    if sequence not in names:
        raise SourceError(f"{uri}: no sequence {sequence!r}; it has {names}")
    ids = store.frame_ids(sequence)
    stamps = store.timestamps_ns(sequence)

    def frames() -> Iterator[Frame]:
        for pos in range(len(ids)):
            try:
                rgb = store.image(sequence, pos)
            except StoreError as exc:
                yield Frame(pos, int(ids[pos]), int(stamps[pos]), None, str(exc))
                continue
            yield Frame(pos, int(ids[pos]), int(stamps[pos]), rgb)

    from core.store.clips import sequence_camera

    try:
        intrinsics = sequence_camera(store, sequence)
    except CameraError:
        intrinsics = None  # infer names the sequence and asks for --fov
    gt = store.poses(sequence)
    return Source("store", uri, sequence, len(ids), gt, intrinsics=intrinsics, _frames=frames)
