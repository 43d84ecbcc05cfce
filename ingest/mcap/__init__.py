"""MCAP camera logs: write (tests, conversions) and read (scan, frames, poses, damage salvage)."""

from ingest.mcap.errors import McapDamageError, McapTopicError
from ingest.mcap.poses import associate_poses, body_to_optical, poses_from_file
from ingest.mcap.reader import (
    CameraLog,
    FramePayload,
    TopicInfo,
    list_topics,
    read_frames,
    scan_camera_log,
)
from ingest.mcap.writer import write_camera_log

__all__ = [
    "CameraLog",
    "FramePayload",
    "McapDamageError",
    "McapTopicError",
    "TopicInfo",
    "associate_poses",
    "body_to_optical",
    "list_topics",
    "poses_from_file",
    "read_frames",
    "scan_camera_log",
    "write_camera_log",
]
