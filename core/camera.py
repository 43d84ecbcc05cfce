"""Pinhole cameras and resampling a frame from one camera into another.

The model sees every frame through one *canonical* camera (``core.model.ModelConfig.camera``):
each sequence's frames are resampled from the sequence's own calibration into it, at training,
evaluation and inference alike, so a model trained on one camera can be run on another.

Conventions (those of :func:`core.geometry.scale_intrinsics`): pixel ``(u, v)`` = (column, row),
the *centre* of column ``u`` at coordinate ``u``; an image of width ``W`` spans ``[-0.5, W - 0.5]``.
A camera-frame point ``(X, Y, Z)`` (KITTI axes: x right, y down, z forward) projects to
``u = fx X / Z + cx``, ``v = fy Y / Z + cy``. No lens distortion (rectified images).

Resampling keeps the optical centre and axes and changes only the intrinsics, so the map from a
destination pixel to the source is affine per axis::

    u_src = src.cx + (u_dst - dst.cx) * src.fx / dst.fx      (and v alike with fy, cy)

Destination pixels whose source position falls outside the source image (its footprint
``[-0.5, W - 0.5] x [-0.5, H - 0.5]``) are :data:`FILL` (black).

Horizontal flip: mirroring an image of camera ``K`` left-right gives the image of the mirrored
scene (x -> -x, ``core.geometry.mirror_x``) seen by :func:`mirror_intrinsics` ``(K)``, whose
principal point is ``W - 1 - cx``. Only a camera with a centred principal point is its own
mirror, which is why the canonical camera must have one (``ModelConfig.validate`` refuses any
other) and why the training flip is applied to the canonical image, after resampling.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from core.errors import PoseConvGRUError

FILL = 0
"""Value (every channel) of destination pixels that see no source pixel: black."""

MATCH_PX = 1e-3
"""Two pixel maps closer than this everywhere (pixels) count as the same: a resample that is a
plain resize is done as one (``cv2.INTER_AREA``), bit for bit what training always did."""

KITTI_FOCAL_PX = 718.856
"""KITTI odometry's colour camera focal length (fx = fy, pixels) at :data:`KITTI_SIZE`."""

KITTI_SIZE = (1241, 376)
"""(width, height) in pixels of KITTI odometry's colour frames (sequences 00-02)."""


class CameraError(PoseConvGRUError):
    """Camera intrinsics are invalid or missing, or an image does not match its camera."""


@dataclass(frozen=True)
class Pinhole:
    """A pinhole camera without distortion, in pixels at ``width`` x ``height``.

    Pixel centres at integer coordinates (see the module docstring): a centred principal point
    is ``((width - 1) / 2, (height - 1) / 2)``.
    """

    fx: float
    """Horizontal focal length, pixels (image columns per unit of X / Z)."""
    fy: float
    """Vertical focal length, pixels (image rows per unit of Y / Z)."""
    cx: float
    """Principal point, column (pixels, pixel centres at integers)."""
    cy: float
    """Principal point, row (pixels)."""
    width: int
    """Image width, pixels."""
    height: int
    """Image height, pixels."""

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise CameraError(f"camera {name} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise CameraError(f"camera {name} must be finite, got {value!r}")
            object.__setattr__(self, name, float(value))
        if self.fx <= 0 or self.fy <= 0:
            raise CameraError(f"camera focal lengths must be > 0, got fx={self.fx} fy={self.fy}")
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value < 1:
                raise CameraError(f"camera {name} must be a positive integer, got {value!r}")
            object.__setattr__(self, name, int(value))

    @classmethod
    def from_fov(cls, hfov_deg: float, width: int, height: int) -> Pinhole:
        """The camera with horizontal field of view ``hfov_deg`` (degrees, edge to edge of the
        image, in (0, 180)), square pixels and a centred principal point."""
        if not isinstance(hfov_deg, (int, float)) or not 0.0 < hfov_deg < 180.0:
            raise CameraError(
                f"field of view {hfov_deg!r} degrees: expected a horizontal FOV in (0, 180), "
                "e.g. --fov 90"
            )
        f = 0.5 * width / math.tan(math.radians(hfov_deg) / 2)
        return cls(f, f, (width - 1) / 2, (height - 1) / 2, width, height)

    @classmethod
    def kitti(cls, width: int, height: int) -> Pinhole:
        """KITTI's colour camera resized to ``width`` x ``height`` (each axis on its own), with
        the principal point centred: the paper's practice, and the model's default camera."""
        return cls(
            KITTI_FOCAL_PX * width / KITTI_SIZE[0],
            KITTI_FOCAL_PX * height / KITTI_SIZE[1],
            (width - 1) / 2,
            (height - 1) / 2,
            width,
            height,
        )

    @property
    def size(self) -> tuple[int, int]:
        """(width, height), pixels."""
        return self.width, self.height

    @property
    def intrinsics(self) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy), pixels."""
        return self.fx, self.fy, self.cx, self.cy

    @property
    def hfov_deg(self) -> float:
        """Horizontal field of view, degrees, from the left edge of the image to the right."""
        left = math.atan((self.cx + 0.5) / self.fx)
        right = math.atan((self.width - 0.5 - self.cx) / self.fx)
        return math.degrees(left + right)

    @property
    def centred(self) -> bool:
        """True when the principal point is the image centre (within :data:`MATCH_PX`)."""
        return (
            abs(self.cx - (self.width - 1) / 2) <= MATCH_PX
            and abs(self.cy - (self.height - 1) / 2) <= MATCH_PX
        )

    def scaled(self, width: int, height: int) -> Pinhole:
        """This camera's image resized to ``width`` x ``height`` (each axis on its own): focal
        lengths scale, the principal point scales about pixel centres."""
        if (width, height) == self.size:
            return self
        sx, sy = width / self.width, height / self.height
        return Pinhole(
            self.fx * sx,
            self.fy * sy,
            (self.cx + 0.5) * sx - 0.5,
            (self.cy + 0.5) * sy - 0.5,
            width,
            height,
        )

    def project(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) camera-frame points (Z > 0) -> (N, 2) pixel coordinates (u, v)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return np.stack(
            [self.fx * p[:, 0] / p[:, 2] + self.cx, self.fy * p[:, 1] / p[:, 2] + self.cy], 1
        )

    def describe(self) -> str:
        return (
            f"fx {self.fx:.2f} fy {self.fy:.2f} cx {self.cx:.2f} cy {self.cy:.2f} px at "
            f"{self.width}x{self.height} (HFOV {self.hfov_deg:.1f} deg)"
        )


def mirror_intrinsics(camera: Pinhole) -> Pinhole:
    """The camera whose image of the mirrored scene (x -> -x) is ``camera``'s image flipped
    left-right: the same focal lengths, principal point ``(W - 1 - cx, cy)``. A centred camera
    is its own mirror."""
    return Pinhole(
        camera.fx, camera.fy, camera.width - 1 - camera.cx, camera.cy, camera.width, camera.height
    )


def _axis_map(src_f, src_c, dst_f, dst_c) -> tuple[float, float]:
    """(a, b) of u_src = a * u_dst + b."""
    a = src_f / dst_f
    return a, src_c - dst_c * a


def _is_resize(src: Pinhole, dst: Pinhole) -> bool:
    """True when resampling ``src`` into ``dst`` is a plain resize: the pixel map and the
    resize's ``u_src = (u_dst + 0.5) * W_src / W_dst - 0.5`` agree within MATCH_PX at both edges."""
    for sf, sc, sn, df, dc, dn in (
        (src.fx, src.cx, src.width, dst.fx, dst.cx, dst.width),
        (src.fy, src.cy, src.height, dst.fy, dst.cy, dst.height),
    ):
        a, b = _axis_map(sf, sc, df, dc)
        for u in (-0.5, dn - 0.5):
            if abs(a * u + b - ((u + 0.5) * sn / dn - 0.5)) > MATCH_PX:
                return False
    return True


def resamples_unchanged(src: Pinhole, dst: Pinhole) -> bool:
    """True when :func:`resample` from ``src`` into ``dst`` returns a frame of ``src``'s size as
    it is (the store already holds frames in the model's camera)."""
    return src.size == dst.size and _is_resize(src, dst)


def resample(img: np.ndarray, src: Pinhole, dst: Pinhole) -> np.ndarray:
    """``img`` (H, W, 3) uint8 seen by camera ``src``, re-projected into camera ``dst`` (same
    optical centre and axes): an (dst.height, dst.width, 3) uint8 image.

    When ``dst`` is ``src`` resized (:meth:`Pinhole.scaled`, within :data:`MATCH_PX`) this is
    exactly ``cv2.resize(img, dst.size, interpolation=cv2.INTER_AREA)`` (``img`` itself at the
    same size). Otherwise an axis the map shrinks (``src.f / dst.f > 1``) is first area-resized
    (``cv2.INTER_AREA``, the anti-aliasing) to the size where the remaining scale is about 1,
    then ``cv2.warpAffine`` interpolates bilinearly (1/32-pixel fixed point) for the remaining
    scale and shift. Destination pixels whose source position lies outside the source image are
    :data:`FILL`; those inside but within half a pixel of its edge repeat the edge pixel.
    """
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise CameraError(
            f"resample: expected an (H, W, 3) uint8 image, got {img.shape} {img.dtype}"
        )
    if (img.shape[1], img.shape[0]) != src.size:
        raise CameraError(
            f"resample: the image is {img.shape[1]}x{img.shape[0]} but its camera is "
            f"{src.width}x{src.height}; the calibration does not belong to these frames"
        )
    if resamples_unchanged(src, dst):
        return img
    if _is_resize(src, dst):
        return cv2.resize(img, dst.size, interpolation=cv2.INTER_AREA)
    # Anti-aliasing: area-shrink each axis the map shrinks to where its scale is about 1.
    inner_w = src.width
    inner_h = src.height
    if src.fx / dst.fx > 1.0:
        inner_w = max(1, round(src.width * dst.fx / src.fx))
    if src.fy / dst.fy > 1.0:
        inner_h = max(1, round(src.height * dst.fy / src.fy))
    inner = src.scaled(inner_w, inner_h)
    if inner.size != src.size:
        img = cv2.resize(img, inner.size, interpolation=cv2.INTER_AREA)
    ax, bx = _axis_map(inner.fx, inner.cx, dst.fx, dst.cx)
    ay, by = _axis_map(inner.fy, inner.cy, dst.fy, dst.cy)
    M = np.array([[ax, 0.0, bx], [0.0, ay, by]])
    out = cv2.warpAffine(
        img,
        M,
        dst.size,
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REPLICATE,
    )
    # Outside the source's footprint there is nothing to see: FILL (per column, per row).
    u = ax * np.arange(dst.width) + bx
    v = ay * np.arange(dst.height) + by
    out[:, (u < -0.5) | (u > inner.width - 0.5)] = FILL
    out[(v < -0.5) | (v > inner.height - 0.5)] = FILL
    return out


def canonical_frame(img: np.ndarray, src: Pinhole, dst: Pinhole, where: str) -> np.ndarray:
    """``img`` of camera ``src`` resampled into the model's camera ``dst``: the one image rule
    of training, evaluation and deployed inference. A frame of another size than its
    calibration's but the same aspect ratio (within 1 %: a log calibrated at full resolution
    that streams half-size images) is resampled from the calibration scaled to it; another
    aspect ratio is an error (a crop or another sensor mode: the calibration does not apply).
    ``where`` names the frame in errors."""
    if img.ndim == 3 and (img.shape[1], img.shape[0]) != src.size:
        w, h = img.shape[1], img.shape[0]
        if abs((w / h) / (src.width / src.height) - 1) <= 0.01:
            src = src.scaled(w, h)
    try:
        return resample(img, src, dst)
    except CameraError as exc:
        raise CameraError(f"{where}: {exc}") from None
