"""Write synthetic or converted camera logs as MCAP (protobuf/foxglove or ROS 2 CDR).

Used by the tests and by anyone who wants a small MCAP to try the ingest on. One image message
per frame on ``camera_topic`` (log time = publish time = ``timestamps_ns[i]``; the header stamp is
``log time + header_offset_ns`` so readers can tell the two apart), optionally one pose message per
frame on ``pose_topic`` and one calibration message at the start.

Poses are camera-to-world 4x4 matrices of the camera *optical* frame (KITTI axes: x right, y down,
z forward; metres), written as a pose of frame ``frame_id`` in parent frame ``"world"``.

Both encodings go through :class:`mcap.writer.Writer` directly, because the protobuf and ROS 2
wrapper writers cannot switch off chunking or the summary/indexes.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import cv2
import numpy as np
from mcap.writer import CompressionType, IndexType
from mcap.writer import Writer as McapWriter
from scipy.spatial.transform import Rotation

from ingest.errors import IngestError
from ingest.mcap.ros2_msgdefs import MSGDEFS

__all__ = ["bayer_mosaic", "write_camera_log"]

CALIBRATION_TOPIC = "/camera/calibration"
WORLD_FRAME = "world"

_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    None: CompressionType.NONE,
}
_RAW_ENCODINGS = (
    "rgb8",
    "bgr8",
    "mono8",
    "bayer_rggb8",
    "bayer_bggr8",
    "bayer_gbrg8",
    "bayer_grbg8",
)


def bayer_mosaic(rgb: np.ndarray, pattern: str) -> np.ndarray:
    """The (H, W) uint8 Bayer mosaic of an (H, W, 3) RGB image; ``pattern`` is the 2x2 tile
    read row by row, e.g. ``"rggb"`` (R at (0, 0), G at (0, 1) and (1, 0), B at (1, 1))."""
    channel = {"r": 0, "g": 1, "b": 2}
    out = np.empty(rgb.shape[:2], np.uint8)
    for k, (dy, dx) in enumerate(((0, 0), (0, 1), (1, 0), (1, 1))):
        out[dy::2, dx::2] = rgb[dy::2, dx::2, channel[pattern[k]]]
    return out


def _raw_pixels(rgb: np.ndarray, encoding: str) -> tuple[np.ndarray, int]:
    """(H, W, C) or (H, W) uint8 pixels in ``encoding`` and their bytes per pixel."""
    if encoding == "rgb8":
        return rgb, 3
    if encoding == "bgr8":
        return np.ascontiguousarray(rgb[..., ::-1]), 3
    if encoding == "mono8":
        return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), 1
    return bayer_mosaic(rgb, encoding.removeprefix("bayer_").removesuffix("8")), 1


def _check_frames(frames: Sequence[np.ndarray], timestamps_ns) -> np.ndarray:
    ts = np.asarray(timestamps_ns, dtype=np.int64)
    if ts.ndim != 1 or ts.shape[0] != len(frames):
        raise IngestError(
            f"write_camera_log: {len(frames)} frames but timestamps_ns has shape {ts.shape}; "
            "pass one timestamp per frame"
        )
    for i, f in enumerate(frames):
        f = np.asarray(f)
        if f.dtype != np.uint8 or f.ndim != 3 or f.shape[2] != 3:
            raise IngestError(
                f"write_camera_log: frame {i} has shape {f.shape} dtype {f.dtype}; "
                "expected (H, W, 3) uint8 RGB"
            )
    return ts


class _Channels:
    """Registers schemas/channels lazily on a raw :class:`McapWriter` and encodes messages."""

    def __init__(self, writer: McapWriter, encoding: str):
        self.writer = writer
        self.encoding = encoding
        self.channels: dict[str, tuple[int, object]] = {}

    def write(self, topic: str, type_name: str, message, log_time: int) -> None:
        if topic not in self.channels:
            if self.encoding == "protobuf":
                from mcap_protobuf.schema import register_schema

                schema_id = register_schema(self.writer, type(message))
                encode = type(message).SerializeToString
                msg_enc = "protobuf"
            else:
                from mcap_ros2._dynamic import serialize_dynamic

                text = MSGDEFS[type_name]
                schema_id = self.writer.register_schema(type_name, "ros2msg", text.encode())
                encode = serialize_dynamic(type_name, text)[type_name]
                msg_enc = "cdr"
            channel_id = self.writer.register_channel(topic, msg_enc, schema_id)
            self.channels[topic] = (channel_id, encode)
        channel_id, encode = self.channels[topic]
        self.writer.add_message(
            channel_id, log_time=int(log_time), data=encode(message), publish_time=int(log_time)
        )


def _split_ns(t: int) -> tuple[int, int]:
    return int(t) // 1_000_000_000, int(t) % 1_000_000_000


def _quat_xyzw(T: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(np.asarray(T, dtype=np.float64)[:3, :3]).as_quat()


def write_camera_log(
    path: str | os.PathLike,
    frames: Sequence[np.ndarray],
    timestamps_ns,
    *,
    poses: np.ndarray | None = None,
    encoding: str = "protobuf",
    image_format: str = "jpeg",
    raw_encoding: str = "rgb8",
    camera_topic: str = "/camera/image",
    pose_topic: str = "/camera/pose",
    pose_schema: str | None = None,
    intrinsics: tuple[float, float, float, float] | None = None,
    compression: str | None = "zstd",
    chunked: bool = True,
    chunk_size: int = 1 << 20,
    index: bool = True,
    header_offset_ns: int = 0,
    frame_id: str = "camera",
    jpeg_quality: int = 90,
    row_padding: int = 0,
    metadata: dict[str, dict[str, str]] | None = None,
) -> None:
    """Write ``frames`` ((H, W, 3) uint8 RGB) as an MCAP camera log at ``path``.

    ``encoding``: ``"protobuf"`` (foxglove.CompressedImage / RawImage, PoseInFrame,
    CameraCalibration) or ``"ros2"`` (sensor_msgs CompressedImage / Image, CameraInfo, and
    ``pose_schema`` ``"geometry_msgs/msg/PoseStamped"`` (default) or ``"nav_msgs/msg/Odometry"``).
    ``image_format``: ``"jpeg"`` / ``"png"`` (compressed image) or ``"raw"`` with ``raw_encoding``
    one of rgb8, bgr8, mono8 (gray from RGB), bayer_rggb8/bggr8/gbrg8/grbg8 (mosaic from RGB).
    ``row_padding``: extra bytes at the end of each raw row (``step = width * bpp + padding``).
    ``poses``: (N, 4, 4) camera-to-world optical-frame poses, one per frame, or None.
    ``intrinsics``: (fx, fy, cx, cy) in pixels -> one calibration message on
    ``/camera/calibration`` at ``timestamps_ns[0]``.
    ``index=False`` writes no summary section and no chunk/message indexes.
    ``metadata``: MCAP Metadata records, name -> {key: string value}.
    """
    ts = _check_frames(frames, timestamps_ns)
    _check_formats(encoding, image_format, raw_encoding, compression)
    poses, pose_schema = _check_poses(poses, len(frames), encoding, pose_schema)
    writer = _open_writer(path, encoding, compression, chunked, chunk_size, index)
    out = _Channels(writer, encoding)
    for name, data in (metadata or {}).items():
        writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})
    h, w = np.asarray(frames[0]).shape[:2] if len(frames) else (0, 0)
    if intrinsics is not None and len(frames):
        out.write(
            CALIBRATION_TOPIC,
            *_calibration(encoding, intrinsics, w, h, int(ts[0]) + header_offset_ns, frame_id),
            int(ts[0]),
        )
    for i, frame in enumerate(frames):
        stamp = int(ts[i]) + int(header_offset_ns)
        type_name, msg = _image(
            encoding,
            np.asarray(frame),
            image_format,
            raw_encoding,
            stamp,
            frame_id,
            jpeg_quality,
            row_padding,
        )
        out.write(camera_topic, type_name, msg, int(ts[i]))
        if poses is not None:
            out.write(
                pose_topic,
                pose_schema,
                _pose(encoding, pose_schema, poses[i], stamp, frame_id),
                int(ts[i]),
            )
    writer.finish()


def _check_formats(encoding: str, image_format: str, raw_encoding: str, compression) -> None:
    """IngestError naming the option of :func:`write_camera_log` that is not one it writes."""
    if encoding not in ("protobuf", "ros2"):
        raise IngestError(
            f"write_camera_log: encoding must be 'protobuf' or 'ros2', got {encoding!r}"
        )
    if image_format not in ("jpeg", "png", "raw"):
        raise IngestError(
            f"write_camera_log: image_format must be jpeg, png or raw, got {image_format!r}"
        )
    if image_format == "raw" and raw_encoding not in _RAW_ENCODINGS:
        raise IngestError(
            f"write_camera_log: raw_encoding must be one of {_RAW_ENCODINGS}, got {raw_encoding!r}"
        )
    if compression not in _COMPRESSION:
        raise IngestError(
            f"write_camera_log: compression must be 'zstd', 'lz4' or None, got {compression!r}"
        )


def _check_poses(poses, n: int, encoding: str, pose_schema: str | None):
    """(poses as (n, 4, 4) float64 or None, the pose schema: ``pose_schema`` checked against
    ``encoding``, or the encoding's default)."""
    if poses is not None:
        poses = np.asarray(poses, dtype=np.float64)
        if poses.shape != (n, 4, 4):
            raise IngestError(
                f"write_camera_log: poses has shape {poses.shape}, expected ({n}, 4, 4)"
            )
    if pose_schema is None:
        pose_schema = (
            "foxglove.PoseInFrame" if encoding == "protobuf" else "geometry_msgs/msg/PoseStamped"
        )
    allowed = (
        ("foxglove.PoseInFrame",)
        if encoding == "protobuf"
        else ("geometry_msgs/msg/PoseStamped", "nav_msgs/msg/Odometry")
    )
    if pose_schema not in allowed:
        raise IngestError(
            f"write_camera_log: pose_schema for {encoding} must be one of {allowed}, got {pose_schema!r}"
        )
    return poses, pose_schema


def _open_writer(path, encoding: str, compression, chunked: bool, chunk_size: int, index: bool):
    """The started :class:`McapWriter` at ``path``; ``index=False``: no summary section,
    statistics or chunk / message indexes."""
    writer = McapWriter(
        os.fspath(path),
        chunk_size=chunk_size,
        compression=_COMPRESSION[compression],
        index_types=IndexType.ALL if index else IndexType.NONE,
        repeat_channels=index,
        repeat_schemas=index,
        use_chunking=chunked,
        use_statistics=index,
        use_summary_offsets=index,
    )
    writer.start(
        profile="ros2" if encoding == "ros2" else "", library="poseconvgru ingest.mcap.writer"
    )
    return writer


def _image(encoding, rgb, image_format, raw_encoding, stamp, frame_id, jpeg_quality, row_padding):
    sec, nsec = _split_ns(stamp)
    h, w = rgb.shape[:2]
    if image_format in ("jpeg", "png"):
        bgr = np.ascontiguousarray(rgb[..., ::-1])
        params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if image_format == "jpeg" else []
        ok, buf = cv2.imencode(".jpg" if image_format == "jpeg" else ".png", bgr, params)
        if not ok:
            raise IngestError(
                f"write_camera_log: cv2 could not encode a {w}x{h} frame as {image_format}"
            )
        data = buf.tobytes()
        if encoding == "protobuf":
            from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

            msg = CompressedImage(frame_id=frame_id, data=data, format=image_format)
            msg.timestamp.seconds, msg.timestamp.nanos = sec, nsec
            return "foxglove.CompressedImage", msg
        header = {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": frame_id}
        return "sensor_msgs/msg/CompressedImage", {
            "header": header,
            "format": image_format,
            "data": data,
        }
    pixels, bpp = _raw_pixels(rgb, raw_encoding)
    step = w * bpp + int(row_padding)
    rows = pixels.reshape(h, w * bpp)
    if row_padding:
        rows = np.concatenate([rows, np.zeros((h, row_padding), np.uint8)], axis=1)
    data = np.ascontiguousarray(rows).tobytes()
    if encoding == "protobuf":
        from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

        msg = RawImage(
            frame_id=frame_id, width=w, height=h, encoding=raw_encoding, step=step, data=data
        )
        msg.timestamp.seconds, msg.timestamp.nanos = sec, nsec
        return "foxglove.RawImage", msg
    header = {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": frame_id}
    return "sensor_msgs/msg/Image", {
        "header": header,
        "height": h,
        "width": w,
        "encoding": raw_encoding,
        "is_bigendian": 0,
        "step": step,
        "data": data,
    }


def _pose(encoding, pose_schema, T, stamp, frame_id):
    sec, nsec = _split_ns(stamp)
    q = _quat_xyzw(T)
    t = np.asarray(T, dtype=np.float64)[:3, 3]
    if encoding == "protobuf":
        from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

        # PoseInFrame has a single frame_id: the parent frame the pose is expressed in.
        msg = PoseInFrame(frame_id=WORLD_FRAME)
        msg.timestamp.seconds, msg.timestamp.nanos = sec, nsec
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = map(float, t)
        o = msg.pose.orientation
        o.x, o.y, o.z, o.w = map(float, q)
        return msg
    pose = {
        "position": {"x": float(t[0]), "y": float(t[1]), "z": float(t[2])},
        "orientation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])},
    }
    header = {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": WORLD_FRAME}
    if pose_schema == "geometry_msgs/msg/PoseStamped":
        return {"header": header, "pose": pose}
    zero3 = {"x": 0.0, "y": 0.0, "z": 0.0}
    return {
        "header": header,
        "child_frame_id": frame_id,
        "pose": {"pose": pose, "covariance": [0.0] * 36},
        "twist": {"twist": {"linear": zero3, "angular": zero3}, "covariance": [0.0] * 36},
    }


def _calibration(encoding, intrinsics, w, h, stamp, frame_id):
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    K = [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]
    R = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    P = [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    sec, nsec = _split_ns(stamp)
    if encoding == "protobuf":
        from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration

        msg = CameraCalibration(
            frame_id=frame_id,
            width=w,
            height=h,
            distortion_model="plumb_bob",
            D=[0.0] * 5,
            K=K,
            R=R,
            P=P,
        )
        msg.timestamp.seconds, msg.timestamp.nanos = sec, nsec
        return "foxglove.CameraCalibration", msg
    roi = {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}
    msg = {
        "header": {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": frame_id},
        "height": h,
        "width": w,
        "distortion_model": "plumb_bob",
        "d": [0.0] * 5,
        "k": K,
        "r": R,
        "p": P,
        "binning_x": 0,
        "binning_y": 0,
        "roi": roi,
    }
    return "sensor_msgs/msg/CameraInfo", msg
