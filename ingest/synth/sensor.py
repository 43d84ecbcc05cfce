"""The camera's sensor and optics after the scene is rendered: vignetting, motion blur, white
balance, exposure gain and noise; and the auto-exposure schedule of a sequence.

Images here are float32 linear RGB in [0, 1] (the renderer's), (H, W, 3). Poses are
camera-to-world (KITTI axes: x right, y down, z forward, metres).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

BLUR_DEPTH_M = 8.0  # the translation part of motion blur is that of a plane this far ahead
ADAPT_S = 0.8  # s: time constant of the auto-exposure following the scene's brightness


@dataclass(frozen=True)
class Sensor:
    """One camera's sensor. The defaults are the original world's camera."""

    noise: float = 1.2  # std of additive noise, 8-bit grey levels (before the gain)
    vignette: float = 0.12  # brightness lost towards the corners: 1 - vignette * r^2 / 2
    shutter_s: float = 0.0  # exposure time, s (motion blur); 0: none
    white_balance: tuple[float, float, float] | None = None  # RGB gains; None: none
    rate_hz: float = 10.0  # frame rate (the motion passed to blur spans one frame)


def vignette_map(width, height, cx, cy, strength) -> np.ndarray:
    """(H, W, 1) float32 brightness factors: 1 at the principal point, darker outwards."""
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    r2 = ((u - cx) / cx) ** 2 + ((v - cy) / (0.5 * height)) ** 2
    return (1.0 - (strength / 2) * r2).astype(np.float32)[..., None]


def motion_blur(img: np.ndarray, K: np.ndarray, motion: np.ndarray, fraction: float) -> np.ndarray:
    """``img`` averaged over the exposure: the camera moves by ``fraction`` of ``motion``
    (inv(P_i) @ P_{i+1}, 4x4) while the shutter is open, centred on the frame's pose. Three
    samples; rotation exact, translation as seen on a plane ``BLUR_DEPTH_M`` ahead."""
    rvec, _ = cv2.Rodrigues(np.ascontiguousarray(motion[:3, :3]))
    t = motion[:3, 3]
    # Under a quarter pixel of smear (a slow or parked car, a short shutter): nothing to do.
    smear = fraction * (K[0, 0] * np.linalg.norm(rvec) + K[0, 0] * np.linalg.norm(t) / BLUR_DEPTH_M)
    if smear < 0.25:
        return img
    Kinv = np.linalg.inv(K)
    h, w = img.shape[:2]
    out = img.copy()
    for a in (-fraction / 3, fraction / 3):
        R, _ = cv2.Rodrigues(rvec * a)
        plane = np.eye(3) - np.outer(a * t, [0.0, 0.0, 1.0 / BLUR_DEPTH_M])
        H = K @ R.T @ plane @ Kinv  # frame pixels -> pixels at time a
        out += cv2.warpPerspective(img, H, (w, h), flags=cv2.INTER_LINEAR,
                                   borderMode=cv2.BORDER_REFLECT)  # fmt: skip
    return out * np.float32(1 / 3)


def exposure_schedule(darkness: np.ndarray, base: float, drift: float, seed: int,
                      rate_hz: float) -> np.ndarray:  # fmt: skip
    """Per-frame gain of an auto-exposure camera.

    ``darkness`` (N,) in [0, 1]: how much of the view is in a tunnel. The camera wants
    ``1 / brightness ** 0.5`` (brightness 1 - 0.7 darkness: it never fully compensates), reaches
    it with a lag of ``ADAPT_S`` (entering a tunnel the frame goes dark first, leaving it
    overexposes), on top of a base gain and a slow drift (auto-exposure hunting).
    """
    darkness = np.asarray(darkness, np.float64)
    rng = np.random.default_rng([int(seed), 0x657870])  # 'exp'
    period, phase = rng.uniform(15.0, 60.0), rng.uniform(0, 2 * np.pi)
    target = 1.0 / (1.0 - 0.7 * darkness) ** 0.5
    k = 1.0 - np.exp(-1.0 / (rate_hz * ADAPT_S))
    gain = np.empty_like(target)
    g = target[0] if len(target) else 1.0
    for i, tg in enumerate(target):
        g += k * (tg - g)
        gain[i] = g
    t = np.arange(len(target)) / rate_hz
    return base * gain * (1.0 + drift * np.sin(2 * np.pi * t / period + phase))


def jpeg_round_trip(rgb: np.ndarray, quality: int) -> np.ndarray:
    """``rgb`` (H, W, 3) uint8 after a JPEG encode and decode at ``quality``."""
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]),
                           [cv2.IMWRITE_JPEG_QUALITY, int(quality)])  # fmt: skip
    if not ok:
        raise RuntimeError(f"cv2 could not JPEG-encode a {rgb.shape[1]}x{rgb.shape[0]} frame")
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].copy()
