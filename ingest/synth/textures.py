"""Procedural textures: tileable band-limited noise and small image tiles for object faces.

Everything here is a pure function of a :class:`numpy.random.Generator`, so a world built from the
same seed gets the same pixels. Textures are float32 in [0, 1] (RGB tiles are (h, w, 3) float32);
they tile seamlessly, because the renderer repeats them with ``cv2.BORDER_WRAP``.
"""

from __future__ import annotations

import cv2
import numpy as np

NOISE_SIZE = 256  # texels per side of the periodic noise tiles
NOISE_PERIOD = 8.0  # texels per feature (wavelength) in a band-limited noise tile


def band_noise(rng: np.random.Generator, size: int = NOISE_SIZE, period: float = NOISE_PERIOD):
    """Periodic noise whose energy sits around one wavelength (``period`` texels).

    Filtering white noise in the Fourier domain keeps it exactly periodic (seamless tiling) and
    band-limited, so the renderer can fade each octave out before it would alias. Returns a
    (size, size) float32 array with zero mean and unit standard deviation.
    """
    white = rng.standard_normal((size, size))
    f = np.fft.fftfreq(size)
    r = np.hypot(f[:, None], f[None, :]) * period  # 1.0 at the centre of the band
    band = np.exp(-(((r - 1.0) / 0.45) ** 2)) * (r > 0)
    noise = np.fft.ifft2(np.fft.fft2(white) * band).real
    noise = (noise - noise.mean()) / (noise.std() + 1e-12)
    return noise.astype(np.float32)


def smooth_noise(rng: np.random.Generator, shape: tuple[int, int], sigma: float) -> np.ndarray:
    """Blurred white noise (wrap-around blur, so it tiles), normalised to zero mean, unit std."""
    white = rng.standard_normal(shape).astype(np.float32)
    n = _wrap_blur(white, sigma) if sigma > 0 else white
    return (n - n.mean()) / (n.std() + 1e-6)


def _wrap_pad(img: np.ndarray, p: int) -> np.ndarray:
    # OpenCV filters reject BORDER_WRAP, so tiles are padded periodically, filtered, cropped.
    return np.pad(img, ((p, p), (p, p)) + ((0, 0),) * (img.ndim - 2), "wrap")


def _wrap_blur(img: np.ndarray, sigma: float) -> np.ndarray:
    p = int(3 * sigma) + 1
    return cv2.GaussianBlur(_wrap_pad(img, p), (0, 0), sigma)[p:-p, p:-p]


def _wrap_streaks(img: np.ndarray, length: int) -> np.ndarray:
    """Vertical box blur (wrapping): white noise becomes wood grain or bark fibres."""
    p = length
    return cv2.blur(_wrap_pad(img, p), (1, length))[p:-p, p:-p]


def facade(rng: np.random.Generator, size: int = 64) -> np.ndarray:
    """One bay of a building facade (about 3 m wide x 3 m tall): wall, window, frame, sill."""
    wall = rng.uniform(0.35, 0.85) * np.array(
        rng.choice([(1.0, 0.93, 0.82), (0.95, 0.9, 0.9), (0.9, 0.75, 0.62), (0.85, 0.85, 0.85)])
    )
    img = np.empty((size, size, 3), np.float32)
    img[:] = wall
    grain = smooth_noise(rng, (size, size), 0.8)[..., None]
    img *= 1.0 + 0.06 * grain
    x0, x1 = int(size * rng.uniform(0.18, 0.3)), int(size * rng.uniform(0.7, 0.82))
    y0, y1 = int(size * rng.uniform(0.15, 0.3)), int(size * rng.uniform(0.65, 0.8))
    glass = np.array([0.18, 0.22, 0.28]) * rng.uniform(0.6, 1.4)
    img[y0:y1, x0:x1] = glass
    # A vertical gradient fakes a sky reflection, so windows differ from flat paint.
    img[y0:y1, x0:x1] *= np.linspace(1.5, 0.8, y1 - y0, dtype=np.float32)[:, None, None]
    frame = max(1, size // 32)
    img[y0 - frame : y0, x0 - frame : x1 + frame] = 0.9 * wall
    img[y1 : y1 + 2 * frame, x0 - 2 * frame : x1 + 2 * frame] = 1.15 * wall  # sill
    img[y0:y1, (x0 + x1) // 2 - frame // 2 : (x0 + x1) // 2 + frame] = 0.85 * wall  # mullion
    img[-frame * 2 :, :] *= 0.8  # floor slab line
    return np.clip(_wrap_blur(img, 0.6), 0.0, 1.0)


def bricks(rng: np.random.Generator, size: int = 64) -> np.ndarray:
    """Brick or concrete-block wall tile (about 1 m x 1 m)."""
    base = np.array(rng.choice([(0.55, 0.25, 0.18), (0.6, 0.58, 0.55), (0.7, 0.62, 0.5)]))
    rows, cols = 8, 4
    img = np.empty((size, size, 3), np.float32)
    hb, wb = size // rows, size // cols
    for r in range(rows):
        shift = (wb // 2) * (r % 2)
        for c in range(cols + 1):
            tone = base * rng.uniform(0.75, 1.15)
            xs = np.arange(c * wb - shift, (c + 1) * wb - shift) % size
            img[r * hb : (r + 1) * hb, xs] = tone
    img[::hb, :] = 0.8 * base + 0.15  # mortar
    for r in range(rows):
        shift = (wb // 2) * (r % 2)
        img[r * hb : (r + 1) * hb, (np.arange(cols) * wb - shift) % size] = 0.8 * base + 0.15
    img *= 1.0 + 0.08 * smooth_noise(rng, (size, size), 0.7)[..., None]
    return np.clip(_wrap_blur(img, 0.5), 0.0, 1.0)


def planks(rng: np.random.Generator, size: int = 64) -> np.ndarray:
    """Wooden fence boards (vertical), about 1 m x 1 m."""
    base = np.array([0.5, 0.36, 0.22]) * rng.uniform(0.7, 1.2)
    img = np.empty((size, size, 3), np.float32)
    img[:] = base
    streaks = smooth_noise(rng, (size, size), 0.0)
    streaks = _wrap_streaks(streaks, 15)
    img *= 1.0 + 0.25 * streaks[..., None]
    board = size // 6
    img[:, ::board] *= 0.45
    return np.clip(_wrap_blur(img, 0.5), 0.0, 1.0)


def bark(rng: np.random.Generator, size: int = 32) -> np.ndarray:
    """Tree bark: dark brown with vertical streaks."""
    base = np.array([0.3, 0.22, 0.15]) * rng.uniform(0.7, 1.3)
    streaks = _wrap_streaks(smooth_noise(rng, (size, size), 0.0), 9)
    img = base * (1.0 + 0.35 * streaks[..., None])
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def foliage(rng: np.random.Generator, size: int = 64) -> np.ndarray:
    """Leaves: blotchy multi-scale greens, a few dark gaps (about 2 m x 2 m)."""
    hue = np.array(rng.choice([(0.2, 0.38, 0.12), (0.15, 0.3, 0.1), (0.28, 0.4, 0.14)]))
    hue = hue * rng.uniform(0.75, 1.2)
    n = 0.6 * smooth_noise(rng, (size, size), 3.0) + 0.5 * smooth_noise(rng, (size, size), 1.0)
    n += 0.3 * smooth_noise(rng, (size, size), 0.0)
    img = hue * np.clip(1.0 + 0.35 * n, 0.2, 2.0)[..., None]
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def metal(rng: np.random.Generator, size: int = 16) -> np.ndarray:
    """Painted metal or concrete for poles (nearly flat grey)."""
    tone = rng.uniform(0.35, 0.7)
    img = np.full((size, size, 3), tone, np.float32)
    img *= 1.0 + 0.05 * smooth_noise(rng, (size, size), 1.0)[..., None]
    return np.clip(img, 0.0, 1.0)


def paint(rgb, size: int = 8) -> np.ndarray:
    """A flat-colour tile (car bodies, signs)."""
    return np.broadcast_to(np.asarray(rgb, np.float32), (size, size, 3)).copy()


def sign(rng: np.random.Generator, size: int = 32) -> np.ndarray:
    """A traffic-sign-like panel: coloured field, white border, a simple glyph."""
    field = np.array(rng.choice([(0.1, 0.25, 0.65), (0.75, 0.1, 0.1), (0.1, 0.45, 0.2)]))
    img = np.full((size, size, 3), 0.92, np.float32)
    b = size // 8
    img[b:-b, b:-b] = field
    g = size // 4
    img[size // 2 - b // 2 : size // 2 + b // 2 + 1, g:-g] = 0.92  # bar
    if rng.uniform() < 0.5:
        img[g:-g, size // 2 - b // 2 : size // 2 + b // 2 + 1] = 0.92  # cross
    return img


def needles(rng: np.random.Generator, size: int = 64) -> np.ndarray:
    """Conifer needles: dark blue-green with fine vertical texture (about 1.5 m x 1.5 m)."""
    hue = np.array(rng.choice([(0.08, 0.2, 0.12), (0.1, 0.24, 0.16), (0.12, 0.2, 0.1)]))
    n = 0.5 * smooth_noise(rng, (size, size), 2.0) + 0.5 * _wrap_streaks(
        smooth_noise(rng, (size, size), 0.0), 5
    )
    img = hue * rng.uniform(0.8, 1.2) * np.clip(1.0 + 0.4 * n, 0.3, 2.0)[..., None]
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def rock(rng: np.random.Generator, size: int = 64) -> np.ndarray:
    """Weathered rock: grey-brown blotches and cracks."""
    base = np.array(rng.choice([(0.5, 0.47, 0.43), (0.42, 0.4, 0.4), (0.55, 0.48, 0.4)]))
    n = 0.7 * smooth_noise(rng, (size, size), 4.0) + 0.4 * smooth_noise(rng, (size, size), 1.0)
    img = base * np.clip(1.0 + 0.25 * n, 0.4, 1.8)[..., None]
    cracks = np.abs(smooth_noise(rng, (size, size), 2.5)) < 0.08
    img[cracks] *= 0.55
    return np.clip(_wrap_blur(img.astype(np.float32), 0.5), 0.0, 1.0)


def corrugated(rng: np.random.Generator, size: int = 64) -> np.ndarray:
    """A shipping container's corrugated steel (one tile ~1.2 m x 2.6 m): vertical ribs."""
    base = np.array(rng.choice([(0.7, 0.25, 0.12), (0.15, 0.3, 0.55), (0.2, 0.45, 0.3),
                                (0.75, 0.6, 0.2), (0.55, 0.55, 0.55)]))  # fmt: skip
    ribs = 0.8 + 0.25 * np.cos(np.arange(size) * 2 * np.pi / (size / 8))
    img = base[None, None] * ribs[None, :, None] * np.ones((size, 1, 1))
    img *= 1.0 + 0.08 * smooth_noise(rng, (size, size), 3.0)[..., None]  # rust and dirt
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def concrete(rng: np.random.Generator, size: int = 64) -> np.ndarray:
    """Tunnel-wall concrete panels (one tile ~4 m): grey, stained, a joint at the tile edge."""
    img = np.full((size, size, 3), rng.uniform(0.55, 0.75), np.float32)
    img *= 1.0 + 0.1 * smooth_noise(rng, (size, size), 3.0)[..., None]
    img *= 1.0 + 0.05 * smooth_noise(rng, (size, size), 0.7)[..., None]
    img[:, :2] *= 0.6
    img[-6:-3] *= 0.8  # a dark stripe near the foot (road spray)
    return np.clip(_wrap_blur(img, 0.5), 0.0, 1.0)


def tunnel_roof(rng: np.random.Generator, size: int = 64) -> np.ndarray:
    """Tunnel ceiling across the road: dark concrete with two rows of bright lamps."""
    img = np.full((size, size, 3), 0.12, np.float32)
    img *= 1.0 + 0.15 * smooth_noise(rng, (size, size), 2.0)[..., None]
    warm = np.array(rng.choice([(1.0, 0.9, 0.6), (0.95, 0.95, 1.0)]), np.float32)
    for c in (size // 3, 2 * size // 3):  # lamp rows along the road (u runs along the road)
        img[c - 2 : c + 2, 8 : size - 8] = warm
    return np.clip(img, 0.0, 1.0)


def mip_chain(img: np.ndarray, min_size: int = 2) -> list[np.ndarray]:
    """Halved copies of a tile down to ``min_size`` texels, for minified (far) faces."""
    chain = [img]
    while min(chain[-1].shape[:2]) >= 2 * min_size:
        chain.append(cv2.resize(chain[-1], None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA))
    return chain
