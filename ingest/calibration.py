"""A camera's calibration from its ROS ``CameraInfo`` (or foxglove ``CameraCalibration``)
message, by the rules of ROS's image pipeline (``image_proc``, ``image_geometry``).

A ``CameraInfo`` describes two images of one camera:

* the **raw** image (``image_raw``, ``image``, ``image_color``, ``image_mono`` ...): intrinsic
  matrix ``K`` (3x3, row-major, pixels) and lens distortion ``D`` of ``distortion_model``;
* the **rectified** image (``image_rect``, ``image_rect_color`` ... : any topic with a ``rect``
  name component), which ``image_proc`` makes by undistorting (and, for stereo, rotating by
  ``R``) the raw one: projection matrix ``P`` (3x4, pixels), no distortion.

So which matrix applies depends on the image topic, not on the message. ``R`` (the rotation of
the rectified stereo frame) is ignored for a raw topic: the raw image's optical frame is the
camera's own, and ``K`` + ``D`` project into it; only the rectified image lives in the rotated
frame, and ``P`` already describes that image.

Pure: no I/O and no project imports (``core.camera.Pinhole`` checks the lens model).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

_RECT_TOKENS = {"rect", "rectified"}


@dataclass(frozen=True)
class CalibrationResult:
    """What a calibration message says about one image topic's frames.

    ``intrinsics`` are pixels at ``size`` (the calibration's resolution, which may differ from
    the frames': scale with :meth:`core.camera.Pinhole.scaled`). Build the camera with
    ``Pinhole(*intrinsics, *size, distortion, coeffs)``.
    """

    intrinsics: tuple[float, float, float, float] | None
    """(fx, fy, cx, cy), pixels; None when the matrix is uncalibrated (all zero, or a focal
    length <= 0, or not finite)."""
    size: tuple[int, int] | None
    """(width, height) of the calibrated image, pixels; None when the message has 0."""
    distortion: str | None
    """``distortion_model`` as the message names it (stripped; None when empty or for a
    rectified topic). Not checked here: :class:`core.camera.Pinhole` normalises it and raises
    :class:`core.camera.CameraError` for a model it cannot undo."""
    coeffs: tuple[float, ...]
    """``D`` as floats, in the message's order; () for a rectified topic."""
    from_matrix: str
    """``"K"`` (raw image: K and D) or ``"P"`` (rectified image: P's left 3x3)."""


def is_rectified_topic(topic: str) -> bool:
    """True when an image topic carries rectified frames: one of its ``/``-separated names has
    an ``_``-separated ``rect`` (or ``rectified``) token, e.g. ``/cam/image_rect``,
    ``/cam/image_rect_color/compressed``, ``/stereo/left/rect/image``."""
    for part in topic.strip("/").split("/"):
        if _RECT_TOKENS & set(part.lower().split("_")):
            return True
    return False


def camera_from_calibration(msg: Any, camera_topic: str) -> CalibrationResult:
    """The calibration of the frames on ``camera_topic`` from ``msg``, a decoded
    ``sensor_msgs/msg/CameraInfo`` (ROS 2: fields ``k d r p``; ROS 1 as the ``rosbags`` library
    decodes it: ``K D R P``) or ``foxglove.CameraCalibration`` (``K D R P``), each with
    ``distortion_model``, ``width`` and ``height``. Fields are read by attribute, either case;
    lists, tuples, numpy arrays and protobuf repeated fields all work.

    * A rectified topic (:func:`is_rectified_topic`): ``P``'s left 3x3 (``fx = P[0]``,
      ``cx = P[2]``, ``fy = P[5]``, ``cy = P[6]``), no distortion. A ``P`` that is missing or
      all zero falls back to ``K`` only when ``D`` is zero and ``R`` the identity (then the
      rectified image *is* the raw one); otherwise the intrinsics are None.
    * Any other topic: ``K`` (``fx = K[0]``, ``cx = K[2]``, ``fy = K[4]``, ``cy = K[5]``) and
      ``D`` of ``distortion_model``. A non-identity ``R`` is ignored (see the module docstring).

    Never raises for the model: an unknown ``distortion_model`` is returned as it is, and
    ``Pinhole(...)`` refuses it with a :class:`core.camera.CameraError` naming the model.
    """
    width = int(_field(msg, "width") or 0)
    height = int(_field(msg, "height") or 0)
    size = (width, height) if width > 0 and height > 0 else None
    K = _floats(_field(msg, "k"))
    D = _floats(_field(msg, "d"))
    R = _floats(_field(msg, "r"))
    P = _floats(_field(msg, "p"))
    model = str(_field(msg, "distortion_model") or "").strip() or None

    if is_rectified_topic(camera_topic):
        intr = _from_p(P)
        if intr is None and not any(D) and _identity_or_absent(R):
            intr = _from_k(K)
            if intr is not None:
                return CalibrationResult(intr, size, None, (), "K")
        return CalibrationResult(intr, size, None, (), "P")
    return CalibrationResult(_from_k(K), size, model, tuple(D), "K")


def _field(msg: Any, name: str) -> Any:
    """``msg.name`` or ``msg.NAME`` (None when neither); never truth-tests an array."""
    for attr in (name, name.upper()):
        value = getattr(msg, attr, None)
        if value is not None:
            return value
    return None


def _floats(value: Any) -> list[float]:
    if value is None:
        return []
    return [float(v) for v in np.asarray(list(value), dtype=np.float64).ravel()]


def _valid(fx: float, fy: float, cx: float, cy: float):
    if not all(math.isfinite(v) for v in (fx, fy, cx, cy)) or fx <= 0 or fy <= 0:
        return None
    return fx, fy, cx, cy


def _from_k(K: list[float]):
    if len(K) != 9:
        return None
    return _valid(K[0], K[4], K[2], K[5])


def _from_p(P: list[float]):
    if len(P) != 12:
        return None
    return _valid(P[0], P[5], P[2], P[6])


def _identity_or_absent(R: list[float]) -> bool:
    return not any(R) or (len(R) == 9 and np.allclose(R, np.eye(3).ravel(), atol=1e-9))
