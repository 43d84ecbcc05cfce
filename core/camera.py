"""Pinhole cameras and resampling a frame from one camera into another.

The model sees every frame through one *canonical* camera (``core.model.ModelConfig.camera``):
each sequence's frames are resampled from the sequence's own calibration into it, at training,
evaluation and inference alike, so a model trained on one camera can be run on another.

Conventions (those of :func:`core.geometry.scale_intrinsics`): pixel ``(u, v)`` = (column, row),
the *centre* of column ``u`` at coordinate ``u``; an image of width ``W`` spans ``[-0.5, W - 0.5]``.
A camera-frame point ``(X, Y, Z)`` (KITTI axes: x right, y down, z forward) projects to
``u = fx X / Z + cx``, ``v = fy Y / Z + cy`` for a camera without distortion.

Lens distortion (ROS ``sensor_msgs/CameraInfo`` ``distortion_model`` and ``D``, OpenCV's
conventions) acts on normalised coordinates ``(x, y) = (X / Z, Y / Z)``: the lens moves them to
``(xd, yd) = distort(x, y)`` and the pixel is ``u = fx xd + cx``, ``v = fy yd + cy``. Supported
models (:data:`DISTORTION_MODELS`): ``plumb_bob`` (k1, k2, p1, p2, k3: radial-tangential,
``cv2.projectPoints`` with 5 coefficients), ``rational_polynomial`` (k1, k2, p1, p2, k3, k4, k5,
k6: OpenCV's rational model) and ``equidistant`` (k1..k4: ``cv2.fisheye``, the distorted
radius is ``theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)`` of the ray's angle
``theta`` off the optical axis). The canonical camera is never distorted.

Resampling keeps the optical centre and axes. Between undistorted cameras the map from a
destination pixel to the source is affine per axis::

    u_src = src.cx + (u_dst - dst.cx) * src.fx / dst.fx      (and v alike with fy, cy)

From a distorted source it is a per-pixel map (the destination pixel's ray through the source's
lens), computed once per camera pair and cached. Destination pixels whose source position falls
outside the source image (its footprint ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``), or whose ray the
lens model cannot image (beyond the angle where its radial map folds back), are :data:`FILL`
(black).

Horizontal flip: mirroring an image of camera ``K`` left-right gives the image of the mirrored
scene (x -> -x, ``core.geometry.mirror_x``) seen by :func:`mirror_intrinsics` ``(K)``, whose
principal point is ``W - 1 - cx``. Only a camera with a centred principal point is its own
mirror, which is why the canonical camera must have one (``ModelConfig.validate`` refuses any
other) and why the training flip is applied to the canonical image, after resampling.
"""

from __future__ import annotations

import functools
import math
import numbers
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

KITTI_K = (KITTI_FOCAL_PX, KITTI_FOCAL_PX, 607.1928, 185.2157)
"""(fx, fy, cx, cy) in pixels at :data:`KITTI_SIZE` of KITTI odometry's colour camera
(sequence 00, ``image_2``): the synthetic world's camera (:func:`kitti_intrinsics`)."""


DISTORTION_MODELS = {
    "plumb_bob": (("k1", "k2", "p1", "p2", "k3"), 4),
    "rational_polynomial": (("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"), 5),
    "equidistant": (("k1", "k2", "k3", "k4"), 4),
}
"""Lens models ``Pinhole`` undoes: name -> (coefficient names in ROS / OpenCV order, the fewest
coefficients accepted; missing trailing ones are 0)."""

_NO_DISTORTION = (None, "", "none")

_IDENTITY_AT_ZERO = ("plumb_bob", "rational_polynomial")
"""Models whose all-zero coefficients are no lens at all. Not ``equidistant``: with k = 0 it is
the ideal fisheye (distorted radius = the ray's angle), which is not a pinhole."""


class CameraError(PoseConvGRUError):
    """Camera intrinsics are invalid or missing, or an image does not match its camera."""


def _supported() -> str:
    return ", ".join(DISTORTION_MODELS)


def _lens(model, coeffs) -> tuple[str | None, tuple[float, ...]]:
    """The normalised (model, coefficients) of a camera, or :class:`CameraError`."""
    if model is not None and not isinstance(model, str):
        raise CameraError(f"camera distortion model must be a name, got {model!r}")
    name = model.strip().lower() if model is not None else None
    if isinstance(coeffs, (str, bytes)):
        raise CameraError(f"camera distortion coefficients must be numbers, got {coeffs!r}")
    try:
        values = list(np.asarray(coeffs, dtype=object).ravel()) if coeffs is not None else []
    except (TypeError, ValueError):  # not a sequence, or a ragged one
        raise CameraError(
            f"camera distortion coefficients must be numbers, got {coeffs!r}"
        ) from None
    for v in values:
        if isinstance(v, bool) or not isinstance(v, numbers.Real):
            raise CameraError(
                f"camera distortion {name!r}: coefficients must be numbers, got {v!r}"
            )
    floats = tuple(float(v) for v in values)
    all_zero = all(v == 0.0 for v in floats)
    if name in _NO_DISTORTION:
        if not all_zero:
            raise CameraError(
                f"camera distortion coefficients {list(floats)} without a distortion model; "
                f"name one (supported: {_supported()})"
            )
        return None, ()
    if name not in DISTORTION_MODELS:
        raise CameraError(
            f"camera distortion model {name!r} cannot be undone; supported: {_supported()}"
        )
    names, fewest = DISTORTION_MODELS[name]
    if name in _IDENTITY_AT_ZERO and all_zero:  # D = 0 (or empty): exactly the pinhole
        return None, ()
    if not fewest <= len(floats) <= len(names):
        count = f"{fewest}" if fewest == len(names) else f"{fewest} to {len(names)}"
        raise CameraError(
            f"camera distortion model {name!r} takes {count} coefficients "
            f"({', '.join(names)}), got {len(floats)}: {list(floats)}; supported: {_supported()}"
        )
    for label, v in zip(names, floats, strict=False):
        if not math.isfinite(v):
            raise CameraError(f"camera distortion {name!r}: {label} must be finite, got {v!r}")
    # -0.0 -> 0.0: equal cameras hash alike and print alike.
    return name, tuple(v + 0.0 for v in floats) + (0.0,) * (len(names) - len(floats))


def _distort(model: str, k: tuple[float, ...], x: np.ndarray, y: np.ndarray):
    """Normalised undistorted (x, y) -> distorted (xd, yd), float64 arrays, OpenCV's formulas."""
    if model == "equidistant":
        r = np.hypot(x, y)
        th = np.arctan(r)
        t2 = th * th
        thd = th * (1.0 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))
        # cv2.fisheye's rule: on the axis (r <= 1e-8) the scale is 1.
        scale = np.divide(thd, r, out=np.ones_like(r), where=r > 1e-8)
        return x * scale, y * scale
    k1, k2, p1, p2, k3 = k[:5]
    k4, k5, k6 = k[5:8] if model == "rational_polynomial" else (0.0, 0.0, 0.0)
    r2 = x * x + y * y
    radial = (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xy2 = 2.0 * x * y
    return (
        x * radial + p1 * xy2 + p2 * (r2 + 2.0 * x * x),
        y * radial + p1 * (r2 + 2.0 * y * y) + p2 * xy2,
    )


def _radial(model: str, k: tuple[float, ...], r: np.ndarray) -> np.ndarray:
    """Distorted radius of undistorted normalised radius ``r`` (tangential terms left out);
    NaN where the rational model's denominator is not positive."""
    if model == "equidistant":
        th = np.arctan(r)
        t2 = th * th
        return th * (1.0 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))
    k1, k2, _, _, k3 = k[:5]
    k4, k5, k6 = k[5:8] if model == "rational_polynomial" else (0.0, 0.0, 0.0)
    r2 = r * r
    den = 1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))
    out = r * (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))) / np.where(den > 0, den, np.nan)
    return out


@functools.lru_cache(maxsize=64)
def _fold_radius(model: str, k: tuple[float, ...], r_need: float) -> float:
    """The largest undistorted normalised radius (<= ``r_need``) up to which the lens's radial
    map keeps growing. Beyond it the model folds back (e.g. plumb_bob with k1 < 0 past
    ``r = 1 / sqrt(3 |k1|)``) and would show the image's centre again: no real ray lands there."""
    r = np.linspace(0.0, r_need, 4097)
    rd = _radial(model, k, r)
    grows = np.isfinite(rd[1:]) & (np.diff(rd) > 0)
    if grows.all():
        return float(r_need)
    return float(r[int(np.argmin(grows))])  # the last radius before the first non-growing step


@dataclass(frozen=True)
class Pinhole:
    """A pinhole camera, optionally with lens distortion, in pixels at ``width`` x ``height``.

    Pixel centres at integer coordinates (see the module docstring): a centred principal point
    is ``((width - 1) / 2, (height - 1) / 2)``. ``distortion`` / ``coeffs`` are normalised on
    construction: the model name lowercased, coefficients padded with zeros to the model's full
    count (plumb_bob 5, rational_polynomial 8, equidistant 4); no model (``None``, ``""``,
    ``"none"``) or plumb_bob / rational_polynomial with all-zero (or no) coefficients is
    ``distortion=None, coeffs=()``, exactly the camera without distortion. An unknown model, a
    wrong number of coefficients or a non-finite one is :class:`CameraError`.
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
    distortion: str | None = None
    """Lens model (:data:`DISTORTION_MODELS`), or None: no distortion."""
    coeffs: tuple[float, ...] = ()
    """The model's coefficients, ROS / OpenCV order, on normalised coordinates (unitless; the
    same at every image size). Empty without distortion."""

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
        model, coeffs = _lens(self.distortion, self.coeffs)
        object.__setattr__(self, "distortion", model)
        object.__setattr__(self, "coeffs", coeffs)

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
    def distorted(self) -> bool:
        """True when the camera has a lens model (frames are not rectified)."""
        return self.distortion is not None

    @property
    def hfov_deg(self) -> float:
        """Horizontal field of view, degrees, from the left edge of the image to the right
        (along the principal row; through the lens for a distorted camera, NaN where the lens
        model does not reach the edge)."""
        left = (self.cx + 0.5) / self.fx
        right = (self.width - 0.5 - self.cx) / self.fx
        if not self.distorted:
            return math.degrees(math.atan(left) + math.atan(right))
        if self.distortion == "equidistant":  # the distorted radius is a function of the angle
            angles = _fisheye_angle(self.coeffs, np.array([left, right]))
        else:
            xy = self.undistort(np.array([[-left, 0.0], [right, 0.0]]))
            angles = np.abs(np.arctan(xy[:, 0]))
        return math.degrees(float(angles.sum()))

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
            self.distortion,  # normalised coordinates: the lens is the same at every size
            self.coeffs,
        )

    def distort(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) normalised undistorted coordinates ``(X / Z, Y / Z)`` -> (N, 2) normalised
        distorted ones (where the lens puts them; ``u = fx xd + cx``). Float64; a copy of
        ``xy`` for a camera without distortion."""
        p = np.array(xy, dtype=np.float64).reshape(-1, 2)
        if not self.distorted:
            return p
        xd, yd = _distort(self.distortion, self.coeffs, p[:, 0], p[:, 1])
        return np.stack([xd, yd], 1)

    def undistort(self, xy: np.ndarray, iterations: int = 50) -> np.ndarray:
        """(N, 2) normalised distorted coordinates -> (N, 2) undistorted ones, the inverse of
        :meth:`distort` by Newton's method (numerical Jacobian; converges to ~1e-12 within the
        lens's monotonic range, rays in front of the camera). NaN where it does not converge
        (beyond the radius the lens model reaches)."""
        target = np.array(xy, dtype=np.float64).reshape(-1, 2)
        if not self.distorted:
            return target
        p = target.copy()
        h = 1e-7
        for _ in range(iterations):
            f = self.distort(p) - target
            if np.all(np.abs(f) < 1e-13):
                break
            jx = (self.distort(p + [h, 0.0]) - self.distort(p - [h, 0.0])) / (2 * h)
            jy = (self.distort(p + [0.0, h]) - self.distort(p - [0.0, h])) / (2 * h)
            det = jx[:, 0] * jy[:, 1] - jy[:, 0] * jx[:, 1]
            with np.errstate(divide="ignore", invalid="ignore"):
                dx = (jy[:, 1] * f[:, 0] - jy[:, 0] * f[:, 1]) / det
                dy = (jx[:, 0] * f[:, 1] - jx[:, 1] * f[:, 0]) / det
            p = p - np.stack([dx, dy], 1)
        bad = ~np.all(np.abs(self.distort(p) - target) < 1e-9, axis=1)
        p[bad] = np.nan
        return p

    def project(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) camera-frame points (Z > 0) -> (N, 2) pixel coordinates (u, v), through the
        lens when the camera is distorted (as ``cv2.projectPoints`` / ``cv2.fisheye``)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if not self.distorted:
            return np.stack(
                [self.fx * p[:, 0] / p[:, 2] + self.cx, self.fy * p[:, 1] / p[:, 2] + self.cy], 1
            )
        d = self.distort(p[:, :2] / p[:, 2:3])
        return np.stack([self.fx * d[:, 0] + self.cx, self.fy * d[:, 1] + self.cy], 1)

    def describe(self) -> str:
        text = (
            f"fx {self.fx:.2f} fy {self.fy:.2f} cx {self.cx:.2f} cy {self.cy:.2f} px at "
            f"{self.width}x{self.height} (HFOV {self.hfov_deg:.1f} deg)"
        )
        if self.distorted:
            names = DISTORTION_MODELS[self.distortion][0]
            lens = ", ".join(f"{n} {v:.6g}" for n, v in zip(names, self.coeffs, strict=True))
            text += f", {self.distortion} lens ({lens})"
        return text


def kitti_intrinsics(width: int, height: int) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy), pixels: the synthetic world's camera at ``width`` x ``height``.

    A camera *defined* at any size from KITTI's calibrated colour camera (:data:`KITTI_K`):
    focal lengths and principal point as the same fractions of the image's width and height
    (each axis on its own; 1280 x 384 and 640 x 192 keep KITTI's aspect ratio within 1 %, other
    sizes get non-square pixels). It is not a resize of recorded frames: resizing an image is
    :meth:`Pinhole.scaled` (the principal point about pixel centres, ``(c + 0.5) s - 0.5``),
    the one rule ingest and deploy use. The renderer draws with these numbers and writes them
    to calib.txt / the calibration topic, so the frames and their calibration always agree.
    Defining the synthetic camera through ``scaled`` instead moves its principal point by
    ``0.5 (1 - s)`` px (-0.37 px at 320 x 96) and re-renders every world: tried in issue 28,
    it changed the demo's figures (one of four seed / thread runs then failed the gate), so
    every world renders as it always has."""
    sx, sy = width / KITTI_SIZE[0], height / KITTI_SIZE[1]
    fx, fy, cx, cy = KITTI_K
    return fx * sx, fy * sy, cx * sx, cy * sy


def _fisheye_angle(k: tuple[float, ...], rd: np.ndarray) -> np.ndarray:
    """Angle off the axis (radians) of the rays an equidistant lens images at distorted radius
    ``rd`` (Newton on the polynomial); NaN where it does not converge."""
    rd = np.abs(np.asarray(rd, dtype=np.float64))
    th = rd.copy()
    for _ in range(50):
        t2 = th * th
        f = th * (1.0 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3])))) - rd
        df = 1.0 + t2 * (3 * k[0] + t2 * (5 * k[1] + t2 * (7 * k[2] + t2 * 9 * k[3])))
        th = th - f / df
    t2 = th * th
    ok = np.abs(th * (1.0 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3])))) - rd) < 1e-9
    return np.where(ok & (th >= 0), th, np.nan)


def mirror_intrinsics(camera: Pinhole) -> Pinhole:
    """The camera whose image of the mirrored scene (x -> -x) is ``camera``'s image flipped
    left-right: the same focal lengths, principal point ``(W - 1 - cx, cy)``. A centred camera
    without distortion is its own mirror.

    A lens mirrors too: the radial terms are even in x and stay; with x -> -x the tangential
    ``p2 (r^2 + 2 x^2)`` term of ``xd`` keeps its sign while ``xd`` must flip, and ``2 p2 x y``
    of ``yd`` flips while ``yd`` must not, so p2 becomes -p2; ``2 p1 x y`` of ``xd`` flips with
    it and ``p1 (r^2 + 2 y^2)`` of ``yd`` stays, so p1 stays."""
    coeffs = camera.coeffs
    if camera.distortion in ("plumb_bob", "rational_polynomial"):
        coeffs = coeffs[:3] + (-coeffs[3],) + coeffs[4:]
    return Pinhole(
        camera.fx,
        camera.fy,
        camera.width - 1 - camera.cx,
        camera.cy,
        camera.width,
        camera.height,
        camera.distortion,
        coeffs,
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
    it is (the store already holds frames in the model's camera). Never for a distorted
    camera: its frames are always undistorted."""
    if src.distorted or dst.distorted:
        return False
    return src.size == dst.size and _is_resize(src, dst)


@functools.lru_cache(maxsize=16)
def _lens_map(src: Pinhole, dst: Pinhole) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``cv2.remap`` maps (fixed point, ``cv2.CV_16SC2`` + ``CV_16UC1``) from the pixels of the
    undistorted ``dst`` to the distorted ``src``, and the (H, W) bool mask of ``dst`` pixels
    that see nothing of it. Cached per camera pair: a sequence computes its map once (16 pairs
    of ~1 MP cost ~100 MB)."""
    x = (np.arange(dst.width, dtype=np.float64) - dst.cx) / dst.fx
    y = (np.arange(dst.height, dtype=np.float64) - dst.cy) / dst.fy
    x, y = np.meshgrid(x, y)
    xd, yd = _distort(src.distortion, src.coeffs, x, y)
    us = src.fx * xd + src.cx
    vs = src.fy * yd + src.cy
    r = np.hypot(x, y)
    fill = ~(np.isfinite(us) & np.isfinite(vs))
    fill |= r > _fold_radius(src.distortion, src.coeffs, float(r.max()))
    fill |= (us < -0.5) | (us > src.width - 0.5) | (vs < -0.5) | (vs > src.height - 0.5)
    us[fill] = 0.0  # keep fixed-point conversion in range; these pixels are FILL anyway
    vs[fill] = 0.0
    map1, map2 = cv2.convertMaps(us.astype(np.float32), vs.astype(np.float32), cv2.CV_16SC2)
    for a in (map1, map2, fill):
        a.setflags(write=False)  # shared by every caller of the cache
    return map1, map2, fill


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

    A distorted ``src`` is undistorted in the same step: the same area-shrink (judged by the
    focal lengths, i.e. the scale at the optical axis), then ``cv2.remap`` bilinearly through
    the per-pixel map of each ``dst`` pixel's ray through the lens (cached per camera pair,
    :func:`_lens_map`); pixels the lens does not image are :data:`FILL` too. ``dst`` must be
    undistorted (:class:`CameraError`).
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
    if dst.distorted:
        raise CameraError(
            f"resample: the destination camera has a {dst.distortion} lens; frames are only "
            "resampled into an undistorted camera (the model's canonical one)"
        )
    if resamples_unchanged(src, dst):
        return img
    if not src.distorted and _is_resize(src, dst):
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
    if inner.distorted:
        map1, map2, fill = _lens_map(inner, dst)
        out = cv2.remap(img, map1, map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        out[fill] = FILL
        return out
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
