"""``deploy infer --mcap-out``: the camera stream and the estimated trajectory as one MCAP for Foxglove.

Topics (foxglove protobuf schemas, frame ids ``world`` and the camera's ``frame_id``):

* the input camera topic: an MCAP source's messages copied byte for byte with their schema and
  encoding (ROS 2 CDR or protobuf), else ``/camera/image`` as ``foxglove.CompressedImage`` JPEG;
* ``/vo/pose``: ``foxglove.PoseInFrame``, the camera's estimated pose in ``world``, every frame;
* ``/tf``: ``foxglove.FrameTransform`` ``world`` -> camera (so the 3D panel moves the camera);
* ``/vo/path``: ``foxglove.PosesInFrame``, the path so far, every ``path_every`` frames and at
  the last frame (every frame would make the file grow with the square of its length).

Poses are camera-to-world in the KITTI camera axes (x right, y down, z forward; metres), the
world being the first frame's camera (or the ground truth's frame when the source has one).
Log time of every message = the frame's stamp. The file is written to ``PATH.tmp`` and renamed
when finished, so a crash never leaves a truncated file under the final name.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import register_schema
from scipy.spatial.transform import Rotation

WORLD = "world"
POSE_TOPIC = "/vo/pose"
TF_TOPIC = "/tf"
PATH_TOPIC = "/vo/path"
IMAGE_TOPIC = "/camera/image"


def _stamp(msg, t_ns: int) -> None:
    msg.timestamp.seconds, msg.timestamp.nanos = (
        int(t_ns) // 1_000_000_000,
        int(t_ns) % 1_000_000_000,
    )


def _fill(position, orientation, T: np.ndarray) -> None:
    """A foxglove Vector3 + Quaternion pair (a Pose's, a FrameTransform's) from a 4x4 pose."""
    x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
    position.x, position.y, position.z = map(float, T[:3, 3])
    orientation.x, orientation.y, orientation.z, orientation.w = (
        float(x),
        float(y),
        float(z),
        float(w),
    )


class TrajectoryMcapWriter:
    """Streams the camera frames and estimated poses into an MCAP (see the module docstring)."""

    def __init__(
        self,
        path: str | Path,
        *,
        camera_topic: str | None = None,
        camera_schema: tuple | None = None,
        frame_id: str = "camera",
        path_every: int = 10,
    ) -> None:
        self.path = Path(path)
        self.tmp = self.path.with_name(self.path.name + ".tmp")
        self.frame_id = frame_id
        self.path_every = max(1, int(path_every))
        self._file = open(self.tmp, "wb")  # noqa: SIM115 (closed in finish/abort)
        self.writer = McapWriter(self._file, compression=CompressionType.ZSTD)
        self.writer.start(profile="", library="poseconvgru deploy infer")
        self.channels: dict[str, int] = {}
        if camera_schema is not None:  # copy-through of an MCAP source's camera channel
            schema, msg_encoding = camera_schema
            sid = self.writer.register_schema(schema.name, schema.encoding, schema.data)
            self.camera_channel = self.writer.register_channel(camera_topic, msg_encoding, sid)
            self.copy = True
        else:
            self.camera_channel = self._channel(camera_topic or IMAGE_TOPIC, CompressedImage)
            self.copy = False
        self.pose_channel = self._channel(POSE_TOPIC, PoseInFrame)
        self.tf_channel = self._channel(TF_TOPIC, FrameTransform)
        self.path_channel = self._channel(PATH_TOPIC, PosesInFrame)
        self.path_msg = PosesInFrame(frame_id=WORLD)
        self.count = 0
        self.last_t = None

    def _channel(self, topic: str, cls) -> int:
        sid = register_schema(self.writer, cls)
        return self.writer.register_channel(topic, "protobuf", sid)

    def _add(self, channel: int, t_ns: int, data: bytes) -> None:
        self.writer.add_message(channel, log_time=int(t_ns), data=data, publish_time=int(t_ns))

    def image(self, t_ns: int, rgb: np.ndarray | None, message: bytes | None) -> None:
        """The camera frame: the source's message bytes when copying, else ``rgb`` as JPEG."""
        if self.copy:
            if message is not None:
                self._add(self.camera_channel, t_ns, message)
            return
        if rgb is None:
            return
        ok, buf = cv2.imencode(
            ".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, 90]
        )
        msg = CompressedImage(frame_id=self.frame_id, data=buf.tobytes(), format="jpeg")
        _stamp(msg, t_ns)
        self._add(self.camera_channel, t_ns, msg.SerializeToString())

    def pose(self, t_ns: int, T: np.ndarray) -> None:
        """The estimated camera-to-world pose at ``t_ns``: /vo/pose, /tf and (every
        ``path_every`` poses) /vo/path."""
        pim = PoseInFrame(frame_id=WORLD)
        _stamp(pim, t_ns)
        _fill(pim.pose.position, pim.pose.orientation, T)
        self._add(self.pose_channel, t_ns, pim.SerializeToString())
        tf = FrameTransform(parent_frame_id=WORLD, child_frame_id=self.frame_id)
        _stamp(tf, t_ns)
        _fill(tf.translation, tf.rotation, T)
        self._add(self.tf_channel, t_ns, tf.SerializeToString())
        pose = self.path_msg.poses.add()
        _fill(pose.position, pose.orientation, T)
        self.count += 1
        self.last_t = t_ns
        if self.count % self.path_every == 0:
            self._path(t_ns)

    def _path(self, t_ns: int) -> None:
        _stamp(self.path_msg, t_ns)
        self._add(self.path_channel, t_ns, self.path_msg.SerializeToString())

    def finish(self) -> Path:
        """Write the last path, the summary and rename into place."""
        if self.last_t is not None and self.count % self.path_every:
            self._path(self.last_t)
        self.writer.finish()
        self._file.close()
        os.replace(self.tmp, self.path)
        return self.path

    def abort(self) -> None:
        """Drop the partial file (an error or Ctrl-C mid-stream)."""
        try:
            self._file.close()
        finally:
            self.tmp.unlink(missing_ok=True)
