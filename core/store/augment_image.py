"""Image augmentations beyond the paper's three: the camera (crop, resolution), the optics
(blur), the exposure and colour pipeline (gain, gamma, colour, per-frame gain) and the sensor
(noise). All off by default; each is one field of ``[data.augment]`` (issue 26).

Every one is drawn once per clip, from the clip's generator, in registry order (after the
paper's three, so their draws are as they were), and applied in that order after the frames
are read, i.e. to frames already resampled into the model's canonical camera:

==============  =====================  =========================================================
name            field (strength)       what one clip gets
==============  =====================  =========================================================
``downscale``   ``downscale_max``      seen by a sensor of ``r`` times the canonical resolution,
                                       ``r`` uniform in [1 - downscale_max, 1]
``crop``        ``crop_max``           seen by a lens whose view is a window of ``c`` of the
                                       canonical one per axis, ``c`` in [1 - crop_max, 1],
                                       placed uniformly; outside it, nothing (``core.camera.FILL``)
``blur``        ``blur_max``           Gaussian blur of sigma uniform in [0, blur_max] pixels
``gain``        ``gain_range``         one linear gain uniform in [1 - a, 1 + a]
``gamma``       ``gamma_range``        gamma log-uniform in [1 / (1 + a), 1 + a]
``colour``      ``colour_range``       per-channel (white-balance) gains in [1 - a, 1 + a]
``frame_gain``  ``frame_gain_range``   each frame its own gain in [1 - a, 1 + a] (exposure that
                                       changes between the frames of a pair)
``noise``       ``noise_max``          Gaussian noise of std uniform in [0, noise_max] grey
                                       levels (8-bit), every pixel its own value, read from a
                                       fixed bank of normal draws at the clip's own offsets
==============  =====================  =========================================================

The photometric ones change the look and leave the geometry as it was, so the targets stand.

The two camera ones keep the frame in the canonical camera, exactly. They simulate a *source*
camera other than the one the store recorded: a window of the canonical view (a narrower lens),
sampled at another resolution (a coarser sensor, or a wider lens over as many pixels), with its
intrinsics updated to match (``fx' = s fx``, ``cx' = s (cx - x0 + 1/2) - 1/2``). That frame then
goes through ``core.camera.resample`` into the canonical camera, as every frame does at ingest
and inference. The model keeps its one camera, and the pixels keep the meaning the targets
need: a pixel's ray is the same, only what the camera saw of it changes. A random crop
*resized to fill the frame* (the usual crop-and-scale) would break this. It zooms, so an image
motion means another rotation and another speed, and the targets would lie.
"""

from __future__ import annotations

import functools

import cv2
import numpy as np

from core.camera import Pinhole, resample
from core.store.augment import ClipCut, Range, augmentation

FRACTION = Range(0.0, 0.9, "a fraction")
RELATIVE = Range(0.0, 0.9, "a relative range: 1 - a .. 1 + a")


def _u(rng: np.random.Generator, n: int | None = None):
    """Uniform [0, 1) draw(s): every draw below makes the same calls at any strength, so an
    augmentation turned on never moves another one's values (``core.store.augment``)."""
    return rng.random() if n is None else rng.random(n)


def _grid(cut: ClipCut) -> Pinhole:
    """A pinhole camera on the clip's pixel grid. Which focal length does not matter: a crop
    or a change of resolution maps pixels by (scale, shift) whatever it is."""
    h, w = cut.frames.shape[1:3]
    return Pinhole.kitti(w, h)


def _each_frame(cut: ClipCut, fn) -> None:
    for f in cut.frames:  # in place: the clip is copied once, when decoded
        f[...] = fn(f)


# ------------------------------------------------------------------------------------------
# The camera


def draw_downscale(rng, strength: float, cut: ClipCut) -> float:
    return 1.0 - float(strength) * _u(rng)


def area_shrink(frame: np.ndarray, w: int, h: int) -> np.ndarray:
    """``frame`` averaged over the pixels of a ``w`` x ``h`` sensor: bilinear to twice that
    size, then each 2x2 block's mean (``cv2.INTER_AREA`` at an integer ratio). OpenCV's area
    resize at a ratio that is not an integer cost 480 us a 320x96 frame here, this 40-100 us;
    at ratio 1/2 it is exactly the area resize."""
    if frame.shape[1::-1] != (2 * w, 2 * h):
        frame = cv2.resize(frame, (2 * w, 2 * h), interpolation=cv2.INTER_LINEAR)
    return cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA)


@augmentation("downscale_max", draw=draw_downscale, valid=FRACTION, off=1.0)
def downscale(cut: ClipCut, r: float) -> None:
    """The clip as a sensor of ``r`` times the canonical resolution saw it: the frame
    averaged over that sensor's pixels (:func:`area_shrink`), then resampled into the canonical
    camera from that camera (``Pinhole.scaled``, the intrinsics times ``r``)."""
    if r >= 1.0:
        return
    canonical = _grid(cut)
    w = max(2, round(canonical.width * r))
    h = max(2, round(canonical.height * r))
    source = canonical.scaled(w, h)
    _each_frame(cut, lambda f: resample(area_shrink(f, w, h), source, canonical))


def draw_crop(rng, strength: float, cut: ClipCut) -> tuple[float, float, float]:
    c, x, y = _u(rng, 3)
    return (1.0 - float(strength) * float(c), float(x), float(y))


def crop_window(width: int, height: int, value) -> tuple[int, int, int, int]:
    """(x0, y0, w, h) in pixels of the window a ``crop`` value keeps."""
    c, fx, fy = value
    w, h = max(2, round(c * width)), max(2, round(c * height))
    return round(fx * (width - w)), round(fy * (height - h)), w, h


@augmentation("crop_max", draw=draw_crop, valid=FRACTION, off=(1.0, 0.0, 0.0))
def crop(cut: ClipCut, value) -> None:
    """The clip as a narrower lens saw it: the window of :func:`crop_window`, as the source
    camera of those pixels (the principal point moved by the window's corner), resampled into
    the canonical camera. Inside the window each pixel is as it was; outside it, FILL."""
    if value[0] >= 1.0:
        return
    canonical = _grid(cut)
    x0, y0, w, h = crop_window(canonical.width, canonical.height, value)
    source = Pinhole(canonical.fx, canonical.fy, canonical.cx - x0, canonical.cy - y0, w, h)
    _each_frame(
        cut,
        lambda f: resample(np.ascontiguousarray(f[y0 : y0 + h, x0 : x0 + w]), source, canonical),
    )


# ------------------------------------------------------------------------------------------
# The optics, the exposure and colour pipeline, the sensor


def draw_blur(rng, strength: float, cut: ClipCut) -> float:
    return float(strength) * _u(rng)


@augmentation("blur_max", draw=draw_blur, valid=Range(0.0, 5.0, "a blur sigma in pixels"), off=0.0)
def blur(cut: ClipCut, sigma: float) -> None:
    """Gaussian blur (defocus, a soft lens) of ``sigma`` pixels, every frame alike."""
    if sigma >= 0.1:  # below, the kernel is one pixel: nothing changes
        _each_frame(cut, lambda f: cv2.GaussianBlur(f, (0, 0), sigma))


def _lut(values: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(values), 0, 255).astype(np.uint8)


_LEVELS = np.arange(256, dtype=np.float64)


def draw_gain(rng, strength: float, cut: ClipCut) -> float:
    return 1.0 + float(strength) * (2.0 * _u(rng) - 1.0)


@augmentation("gain_range", draw=draw_gain, valid=RELATIVE, off=1.0)
def gain(cut: ClipCut, g: float) -> None:
    """One linear gain (exposure, aperture) over the whole clip."""
    if g != 1.0:
        lut = _lut(_LEVELS * g)
        _each_frame(cut, lambda f: cv2.LUT(f, lut))


def draw_gamma(rng, strength: float, cut: ClipCut) -> float:
    return float(np.exp(np.log1p(float(strength)) * (2.0 * _u(rng) - 1.0)))


@augmentation("gamma_range", draw=draw_gamma, valid=RELATIVE, off=1.0)
def gamma(cut: ClipCut, g: float) -> None:
    """Another tone curve: levels mapped by ``255 (x / 255) ** g``."""
    if g != 1.0:
        lut = _lut(255.0 * (_LEVELS / 255.0) ** g)
        _each_frame(cut, lambda f: cv2.LUT(f, lut))


def draw_colour(rng, strength: float, cut: ClipCut) -> tuple[float, float, float]:
    return tuple(float(v) for v in 1.0 + float(strength) * (2.0 * _u(rng, 3) - 1.0))


@augmentation("colour_range", draw=draw_colour, valid=RELATIVE, off=(1.0, 1.0, 1.0))
def colour(cut: ClipCut, gains) -> None:
    """Per-channel (R, G, B) gains: another white balance."""
    if any(g != 1.0 for g in gains):
        lut = np.stack([_lut(_LEVELS * g) for g in gains], axis=1).reshape(256, 1, 3)
        _each_frame(cut, lambda f: cv2.LUT(f, lut))


def draw_frame_gain(rng, strength: float, cut: ClipCut) -> tuple[float, ...]:
    return tuple(
        float(v) for v in 1.0 + float(strength) * (2.0 * _u(rng, len(cut.positions)) - 1.0)
    )


@augmentation("frame_gain_range", draw=draw_frame_gain, valid=RELATIVE, off=())
def frame_gain(cut: ClipCut, gains) -> None:
    """Each frame its own gain (auto-exposure stepping between frames): the two frames of a
    pair no longer match in brightness, which a network reading motion must not mind. ``off``
    (a clip cut by hand) is the empty tuple."""
    for f, g in zip(cut.frames, gains, strict=False):
        if g != 1.0:
            f[...] = cv2.LUT(f, _lut(_LEVELS * g))


def draw_noise(rng, strength: float, cut: ClipCut) -> tuple[float, int]:
    std = float(strength) * _u(rng)
    return (std, int(rng.integers(1 << 24)))  # < 2**24: exact in a float32 batch tensor


_BANK = 1 << 20
"""Standard normal draws the noise of a clip is read from, from an offset its seed gives:
drawing ~460,000 of them for every 5-frame clip of 320x96 cost 8 ms (a 4-clip batch 25 % of
the long recipe's step); read from a bank, 0.5 ms. Frames a clip apart never line up with
the same stretch of it: the offsets are the clip's own."""


@functools.cache
def _noise_bank() -> np.ndarray:
    return np.random.default_rng(0x6E6F697365).standard_normal(_BANK, dtype=np.float32)  # 'noise'


@augmentation("noise_max", draw=draw_noise, valid=Range(0.0, 25.0, "grey levels"), off=(0.0, 0))
def noise(cut: ClipCut, value) -> None:
    """Sensor noise: Gaussian, ``std`` 8-bit grey levels, every pixel and channel its own value
    (read from a fixed bank of normal draws at offsets the clip's drawn seed gives, one offset
    per frame, so the clip is the same every time it is cut)."""
    std, seed = value
    if std <= 0.0:
        return
    bank, n = _noise_bank(), cut.frames[0].size
    offsets = np.random.default_rng(int(seed)).integers(0, _BANK, len(cut.frames))
    for f, off in zip(cut.frames, offsets, strict=True):
        idx = (off + np.arange(n)) % _BANK if off + n > _BANK else slice(off, off + n)
        out = f.astype(np.float32).reshape(-1)
        out += bank[idx] * np.float32(std)
        np.clip(np.rint(out, out=out), 0, 255, out=out)
        f[...] = out.astype(np.uint8).reshape(f.shape)
