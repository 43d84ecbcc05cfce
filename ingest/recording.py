"""The one reading layer under ``ingest mcap``, ``ingest rosbag`` and ``deploy infer``.

A *recording* is what a user points the tools at:

=================  ==========================================  ===============================
kind               what it is                                   read by
=================  ==========================================  ===============================
``mcap``           one ``.mcap`` file                           :mod:`ingest.mcap.reader`
``rosbag2-mcap``   a rosbag2 folder of MCAP splits              :mod:`ingest.mcap.reader`
``rosbag2-sqlite3`` a rosbag2 folder of ``.db3`` splits         :mod:`ingest.rosbag.reader`
``rosbag1``        a ROS 1 ``.bag`` file                        :mod:`ingest.rosbag.reader`
=================  ==========================================  ===============================

MCAP files (alone or split) go through this project's own MCAP reader, which checks CRCs, names
damage by file and byte offset and salvages around it; sqlite3 folders and ROS 1 bags go
through the ``rosbags`` library. Both give the same :class:`~ingest.mcap.reader.CameraLog`, and
everything after the scan is shared: :func:`camera_poses` (a pose topic, the TF tree, or a
body pose topic combined with the static chain to the camera) and the calibration with its lens.

Camera poses (camera-optical-to-world 4x4, KITTI camera axes, metres), in this order:

1. ``--pose-topic T``: that topic's poses. When its messages are of a body frame (an
   Odometry's ``child_frame_id``, or ``--pose-frame``) other than the camera's frame, they are
   combined with the static TF chain from that frame to the camera:
   ``T_world_cam = T_world_body @ T_body_cam``.
2. No ``--pose-topic``, and the recording has a TF tree that holds the camera's frame (the
   image header's ``frame_id``, or ``--camera-frame``): the chain from ``--world-frame``
   (default: the tree's root) to it, at each image stamp (:class:`ingest.tf.TfTree`).
3. Otherwise the only pose topic, taken as the camera optical frame's pose (as before TF).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ingest.mcap.reader import CameraLog, FramePayload, TopicInfo, list_topics, scan_camera_log
from ingest.rosbag.metadata import RecordingError, is_bag_folder, read_bag_folder

__all__ = [
    "KINDS",
    "PoseOptions",
    "Recording",
    "camera_poses",
    "carry_log",
    "read_log_frames",
    "find_recording",
    "list_recording_topics",
    "scan_recording",
    "tf_tree",
]

KINDS = ("mcap", "rosbag2-mcap", "rosbag2-sqlite3", "rosbag1")


@dataclass(frozen=True)
class Recording:
    """A recording found on disk: ``path`` as given, its ``kind`` (see :data:`KINDS`) and its
    data ``files`` in order (one for a file, the splits for a rosbag2 folder)."""

    path: Path
    kind: str
    files: tuple[Path, ...]

    @property
    def backend(self) -> str:
        return "mcap" if self.kind in ("mcap", "rosbag2-mcap") else "rosbags"

    @property
    def stem(self) -> str:
        """The name a sequence gets by default: the file's stem, or the folder's name."""
        return self.path.stem if self.path.is_file() else self.path.name


def find_recording(path: str | os.PathLike, kinds=KINDS, command: str = "ingest mcap") -> Recording:
    """What ``path`` is, checked: a ``.mcap`` file, a rosbag2 folder (its metadata.yaml and every
    split file), or a ROS 1 ``.bag``; :class:`RecordingError` when it is none of ``kinds``
    (naming the command that reads it) or is incomplete."""
    p = Path(path)
    if p.is_dir():
        if not is_bag_folder(p):
            raise RecordingError(
                f"{p}: a folder, but not a rosbag2 recording (no metadata.yaml, no .mcap or .db3 files)"
            )
        folder = read_bag_folder(p)
        kind = f"rosbag2-{folder.storage}"
        if folder.compression_mode or folder.compression_format:
            raise RecordingError(
                f"{p / 'metadata.yaml'}: the recording is compressed ({folder.compression_mode or 'file'} "
                f"mode, {folder.compression_format or '?'}); decompress it first with `ros2 bag decompress {p}`"
            )
        rec = Recording(p, kind, folder.files)
    elif p.is_file():
        suffix = p.suffix.lower()
        if suffix == ".bag":
            rec = Recording(p, "rosbag1", (p,))
        elif suffix == ".db3":
            raise RecordingError(
                f"{p}: one split of a sqlite3 rosbag2 folder; give the folder ({p.parent}) with `ingest rosbag`"
            )
        else:
            rec = Recording(p, "mcap", (p,))
    else:
        raise RecordingError(f"{p}: no such file or folder")
    if rec.kind not in kinds:
        raise RecordingError(
            f"{p}: a {_KIND_TEXT[rec.kind]}, which `{command}` does not read; use `ingest rosbag {p}` "
            "(or `deploy infer MODEL " + str(p) + "`)"
        )
    return rec


_KIND_TEXT = {
    "mcap": "MCAP file",
    "rosbag2-mcap": "rosbag2 folder (MCAP storage)",
    "rosbag2-sqlite3": "rosbag2 folder of sqlite3 storage (.db3)",
    "rosbag1": "ROS 1 bag",
}


def scan_recording(
    rec: Recording,
    camera_topic: str | None = None,
    pose_topic: str | None = None,
    salvage: bool = False,
    tf_only: bool = False,
) -> CameraLog:
    """The one-pass scan of a recording (see :func:`ingest.mcap.reader.scan_camera_log`);
    ``tf_only``: just its TF tree (a recording without a camera, for ``--list-topics``)."""
    if rec.backend == "mcap":
        return scan_camera_log(
            rec.path,
            camera_topic=camera_topic,
            pose_topic=pose_topic,
            salvage=salvage,
            files=list(rec.files) if rec.kind != "mcap" else None,
            tf_only=tf_only,
        )
    from ingest.rosbag.reader import scan_bag

    return scan_bag(
        rec.path, camera_topic, pose_topic, salvage, files=list(rec.files), tf_only=tf_only
    )


def read_log_frames(
    log: CameraLog, first: int, last: int, salvage: bool = False, rgb: bool = True
) -> Iterator[FramePayload]:
    """Decoded frames ``first..last`` of any scan (see :func:`ingest.mcap.reader.read_frames`)."""
    if log.backend == "rosbags":
        from ingest.rosbag.reader import read_bag_frames

        return read_bag_frames(log, first, last, salvage, rgb)
    from ingest.mcap.reader import read_frames

    return read_frames(log, first, last, salvage, rgb)


def carry_log(log: CameraLog) -> CameraLog:
    """The scan with the bytes its frames need, for a worker that cannot see the recording."""
    if log.backend == "rosbags":
        from ingest.rosbag.reader import carry_bag

        return carry_bag(log)
    return log.carry()


def list_recording_topics(rec: Recording) -> list[TopicInfo]:
    if rec.backend == "mcap":
        return list_topics(rec.path, files=list(rec.files) if rec.kind != "mcap" else None)
    from ingest.rosbag.reader import list_bag_topics

    return list_bag_topics(rec.path)


def tf_tree(log: CameraLog):
    """The recording's TF tree (:class:`ingest.tf.TfTree`), or None when it has no /tf."""
    if not log.tf:
        return None
    from ingest.tf import TfTree

    return TfTree.from_samples(log.tf, where=log.path)


@dataclass(frozen=True)
class PoseOptions:
    """How to find the camera's pose (see the module docstring). ``pose_topic_given``: the
    user named the pose topic (then it wins over TF)."""

    pose_topic_given: bool = False
    world_frame: str | None = None
    camera_frame: str | None = None
    pose_frame: str | None = None
    max_gap_ns: int = 250_000_000


def camera_poses(log: CameraLog, opts: PoseOptions) -> tuple[np.ndarray, dict | None, list[str]]:
    """(poses (N, 4, 4) at the frame stamps, NaN where none; the association report or None
    when the recording gives no poses; notes for the ingest report). ``extra`` words of where
    the poses came from are in ``report["source"]``."""
    from ingest.mcap.poses import associate_poses

    n = len(log)
    notes: list[str] = []
    tree = tf_tree(log)
    camera = opts.camera_frame or log.camera_frame
    if opts.pose_topic_given and log.pose_topic is not None:
        poses, stats = associate_poses(log.stamps_ns, log.pose_times_ns, log.poses, opts.max_gap_ns)
        body = opts.pose_frame or log.pose_frame
        stats["source"] = f"pose topic {log.pose_topic}"
        if body and camera and body != camera:
            if tree is None:
                raise RecordingError(
                    f"{log.path}: {log.pose_topic} gives the pose of {body}, not of the camera ({camera}), and the recording has no /tf_static to join them; pass --pose-frame {camera} if its poses are the camera's"
                )
            T = tree.static_transform(body, camera)
            if T is None:
                raise RecordingError(
                    f"{log.path}: {log.pose_topic} gives the pose of {body}, but the TF chain from {body} to the camera frame {camera} is not static (or missing); frames: {', '.join(sorted(tree.frames))}"
                )
            poses = poses @ T
            stats["source"] += f" ({body}) with the static chain {body} -> {camera}"
        return poses, stats, notes
    use_tf = (
        tree is not None
        and camera is not None
        and (camera in tree.frames or opts.camera_frame or opts.world_frame)
    )
    if use_tf:
        world = opts.world_frame or tree.root
        poses, stats = tree.poses_at(world, camera, log.stamps_ns, opts.max_gap_ns)
        stats["source"] = f"TF {stats.get('path', f'{world} -> {camera}')}"
        if "optical" not in camera:
            notes.append(
                f"camera frame {camera!r} is not named *_optical_frame; it is taken as an optical "
                "frame (x right, y down, z forward), as REP 103 asks of an image's frame_id"
            )
        return poses, stats, notes
    if tree is not None and camera is not None and log.pose_topic is None:
        notes.append(
            f"the TF tree does not hold the camera's frame {camera!r} (frames: {', '.join(sorted(tree.frames))}); "
            "pass --camera-frame to take the camera's pose from TF"
        )
    if log.pose_topic is not None and len(log.pose_times_ns):
        poses, stats = associate_poses(log.stamps_ns, log.pose_times_ns, log.poses, opts.max_gap_ns)
        stats["source"] = f"pose topic {log.pose_topic}"
        return poses, stats, notes
    return np.full((n, 4, 4), np.nan), None, notes
