"""Recognise camera-log schemas and decode their messages: images, poses, calibration.

Message *parsing* (protobuf / ROS 2 CDR -> object) goes through the ``mcap_protobuf`` and
``mcap_ros2`` decoder factories; pixel decoding (JPEG/PNG via OpenCV, raw encodings, Bayer
demosaic) is separate so that a scan can read stamps without touching pixels.

Time stamps: a message's *stamp* is its header stamp (protobuf ``timestamp``, ROS ``header.stamp``)
in integer nanoseconds when present and nonzero, else its MCAP log time.

Poses: 4x4 float64 ``T_parent_child`` built from position (metres) and the unit quaternion
(x, y, z, w) of the message; the reader interprets them as camera-optical-to-world.
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np

__all__ = [
    "CALIBRATION_SCHEMAS",
    "IMAGE_SCHEMAS",
    "POSE_SCHEMAS",
    "TF_SCHEMAS",
    "MessageParser",
    "PixelDecodeError",
    "decode_image",
    "normalise_schema_name",
    "pose_of",
    "role_of",
    "stamp_of",
]

#: Image schemas and the message encoding they are recognised with.
IMAGE_SCHEMAS = {
    "foxglove.CompressedImage": "protobuf",
    "foxglove.RawImage": "protobuf",
    "sensor_msgs/msg/CompressedImage": "cdr",
    "sensor_msgs/msg/Image": "cdr",
}
POSE_SCHEMAS = {
    "foxglove.PoseInFrame": "protobuf",
    "geometry_msgs/msg/PoseStamped": "cdr",
    "geometry_msgs/msg/PoseWithCovarianceStamped": "cdr",
    "nav_msgs/msg/Odometry": "cdr",
}
CALIBRATION_SCHEMAS = {
    "foxglove.CameraCalibration": "protobuf",
    "sensor_msgs/msg/CameraInfo": "cdr",
}
#: The TF tree's messages (``/tf``, ``/tf_static``): camera poses by chaining frames.
TF_SCHEMAS = {"tf2_msgs/msg/TFMessage": "cdr"}
_COMPRESSED = {"foxglove.CompressedImage", "sensor_msgs/msg/CompressedImage"}

# OpenCV names Bayer patterns after the second row's 2nd/3rd pixels, so ROS "rggb" is
# OpenCV "BG" (the same mapping cv_bridge uses).
_BAYER_CODES = {
    "bayer_rggb8": cv2.COLOR_BayerBG2RGB,
    "bayer_bggr8": cv2.COLOR_BayerRG2RGB,
    "bayer_gbrg8": cv2.COLOR_BayerGR2RGB,
    "bayer_grbg8": cv2.COLOR_BayerGB2RGB,
}


class PixelDecodeError(ValueError):
    """An image payload cannot be turned into RGB pixels (the text says why)."""


def normalise_schema_name(name: str) -> str:
    """``sensor_msgs/Image`` (ROS 1 style) -> ``sensor_msgs/msg/Image``; others unchanged."""
    parts = name.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name


def _known(table: dict[str, str], schema_name: str, message_encoding: str) -> bool:
    return table.get(normalise_schema_name(schema_name)) == message_encoding


def role_of(schema_name: str | None, message_encoding: str) -> str | None:
    """``"image"``, ``"pose"``, ``"calibration"``, ``"tf"`` or None for a channel's schema +
    encoding."""
    if not schema_name:
        return None
    if _known(IMAGE_SCHEMAS, schema_name, message_encoding):
        return "image"
    if _known(POSE_SCHEMAS, schema_name, message_encoding):
        return "pose"
    if _known(CALIBRATION_SCHEMAS, schema_name, message_encoding):
        return "calibration"
    if _known(TF_SCHEMAS, schema_name, message_encoding):
        return "tf"
    return None


class MessageParser:
    """Parses message bytes into objects, one cached decoder per schema id."""

    def __init__(self) -> None:
        from mcap_protobuf.decoder import DecoderFactory as ProtobufFactory
        from mcap_ros2.decoder import DecoderFactory as Ros2Factory

        self._factories = [ProtobufFactory(), Ros2Factory()]
        self._decoders: dict[tuple, Any] = {}

    def parse(self, schema, message_encoding: str, data: bytes) -> Any:
        # Keyed by the schema's content, not its id alone: the files of a split recording
        # number their schemas each on their own (bytes cache their hash, so this is cheap).
        key = (schema.id, schema.name, schema.data)
        decoder = self._decoders.get(key)
        if decoder is None:
            for factory in self._factories:
                decoder = factory.decoder_for(message_encoding, schema)
                if decoder is not None:
                    break
            if decoder is None:
                raise ValueError(f"no decoder for schema {schema.name!r} ({message_encoding})")
            self._decoders[key] = decoder
        return decoder(data)


def stamp_of(msg: Any, log_time: int) -> int:
    """Header stamp in ns when present and nonzero, else ``log_time``."""
    ts = getattr(msg, "timestamp", None)
    if ts is not None and hasattr(ts, "seconds"):  # google.protobuf.Timestamp
        ns = int(ts.seconds) * 1_000_000_000 + int(ts.nanos)
    else:
        header = getattr(msg, "header", None)
        stamp = getattr(header, "stamp", None)
        if stamp is None:
            return int(log_time)
        ns = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    return ns if ns != 0 else int(log_time)


def pose_of(schema_name: str, msg: Any) -> np.ndarray:
    """4x4 float64 pose of a PoseInFrame / PoseStamped / PoseWithCovarianceStamped / Odometry."""
    name = normalise_schema_name(schema_name)
    if name in ("foxglove.PoseInFrame", "geometry_msgs/msg/PoseStamped"):
        pose = msg.pose
    else:  # Odometry and PoseWithCovarianceStamped wrap a PoseWithCovariance
        pose = msg.pose.pose
    p, o = pose.position, pose.orientation
    # Plain floats, not numpy: a scan converts every pose message and small-array calls cost
    # ~70 us per message (a third of the scan) where this costs a few.
    x, y, z, w = float(o.x), float(o.y), float(o.z), float(o.w)
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if not math.isfinite(norm) or norm < 1e-9:
        raise ValueError(f"orientation quaternion {[x, y, z, w]} (x, y, z, w) is not a rotation")
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    t = [float(p.x), float(p.y), float(p.z)]
    if not all(math.isfinite(v) for v in t):
        raise ValueError(f"position {t} is not finite")
    # The rotation matrix of a unit quaternion (x, y, z, w), as scipy's from_quat().as_matrix().
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w), t[0]],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w), t[1]],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y), t[2]],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def compressed_format(fmt: str, data: bytes) -> str | None:
    """ "jpeg" / "png" from a CompressedImage ``format`` string, else from the magic bytes."""
    f = fmt.lower()
    if "png" in f:
        return "png"
    if "jpeg" in f or "jpg" in f:
        return "jpeg"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "png"
    if data[:2] == b"\xff\xd8":
        return "jpeg"
    return None


def decode_image(
    schema_name: str, msg: Any, rgb: bool = True
) -> tuple[np.ndarray, bytes | None, str | None]:
    """(rgb (H, W, 3) uint8, original compressed bytes or None, "jpeg"/"png"/None).

    ``rgb=False`` leaves a compressed image in OpenCV's BGR order (for callers that keep the
    original bytes and decode only to prove them readable). Raises :class:`PixelDecodeError`
    with a short reason when the payload does not decode.
    """
    name = normalise_schema_name(schema_name)
    if name in _COMPRESSED:
        data = bytes(msg.data)
        fmt = compressed_format(msg.format, data)
        if fmt is None:
            raise PixelDecodeError(f"compressed format {msg.format!r} is neither JPEG nor PNG")
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise PixelDecodeError(f"{fmt.upper()} does not decode ({len(data)} bytes)")
        return (cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB) if rgb else bgr), data, fmt
    return _raw_to_rgb(msg), None, None


def _raw_to_rgb(msg: Any) -> np.ndarray:
    w, h, step, enc = int(msg.width), int(msg.height), int(msg.step), str(msg.encoding).lower()
    bpp = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1, "8uc3": 3}.get(enc)
    if bpp is None and enc in _BAYER_CODES:
        bpp = 1
    if bpp is None:
        raise PixelDecodeError(
            f"raw encoding {msg.encoding!r} is not supported (rgb8, bgr8, rgba8, bgra8, mono8, bayer_*8)"
        )
    if w <= 0 or h <= 0:
        raise PixelDecodeError(f"image size {w}x{h} is empty")
    step = step or w * bpp
    data = bytes(msg.data)
    if step < w * bpp or len(data) < step * (h - 1) + w * bpp:
        raise PixelDecodeError(
            f"{len(data)} data bytes do not hold {h} rows of step {step} for {w}x{h} {enc}"
        )
    # Honour ``step``: rows may be padded beyond width * bytes-per-pixel.
    buf = np.frombuffer(data, np.uint8, count=min(len(data), step * h))
    if buf.size < step * h:
        buf = np.concatenate([buf, np.zeros(step * h - buf.size, np.uint8)])
    px = buf.reshape(h, step)[:, : w * bpp].reshape(h, w, bpp)
    if enc in ("rgb8", "8uc3"):
        return np.ascontiguousarray(px)
    if enc == "bgr8":
        return np.ascontiguousarray(px[..., ::-1])
    if enc == "rgba8":
        return np.ascontiguousarray(px[..., :3])
    if enc == "bgra8":
        return np.ascontiguousarray(px[..., 2::-1])
    if enc in _BAYER_CODES:
        return cv2.cvtColor(np.ascontiguousarray(px[..., 0]), _BAYER_CODES[enc])
    return np.repeat(px, 3, axis=2)  # mono8: gray replicated to RGB
