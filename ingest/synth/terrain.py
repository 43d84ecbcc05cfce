"""Hills: a smooth ground height field over the whole world, y = height(x, z).

World frame: x right, z forward, y down (gravity), metres; ``height`` returns the ground's y
(larger = lower ground). The field is a sum of a few long plane waves (120-600 m wavelength) in
random directions, so a path that crosses itself meets the same ground both times. Their
amplitudes are scaled so the steepest grade anywhere is at most ``max_grade`` (rise over run):
the sum of amplitude x wavenumber bounds the gradient.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

WAVELENGTHS_M = (120.0, 600.0)
N_WAVES = 4


@dataclass(frozen=True)
class Terrain:
    """Plane waves: rows of (kx, kz, amplitude m, phase rad); no rows is flat ground at y = y0."""

    waves: np.ndarray  # (K, 4)
    y0: float = 0.0  # m: ground y where every wave is zero

    @classmethod
    def flat(cls, y0: float = 0.0) -> Terrain:
        return cls(np.zeros((0, 4)), float(y0))

    @classmethod
    def draw(cls, rng: np.random.Generator, max_grade: float, y0: float = 0.0) -> Terrain:
        """Random hills whose steepest grade is at most ``max_grade``."""
        lam = np.exp(rng.uniform(*np.log(WAVELENGTHS_M), N_WAVES))
        k = 2 * np.pi / lam
        ang = rng.uniform(0, 2 * np.pi, N_WAVES)
        share = rng.dirichlet(np.ones(N_WAVES))
        amp = max(float(max_grade), 0.0) * share / k  # sum(amp * k) == max_grade
        waves = np.stack(
            [k * np.cos(ang), k * np.sin(ang), amp, rng.uniform(0, 2 * np.pi, N_WAVES)]
        )
        return cls(waves.T.copy(), float(y0))

    def height(self, x, z) -> np.ndarray:
        """Ground y (m, down) at world (x, z)."""
        x, z = np.asarray(x, np.float64), np.asarray(z, np.float64)
        y = np.full(np.broadcast(x, z).shape, self.y0)
        for kx, kz, a, ph in self.waves:
            y = y - a * np.sin(kx * x + kz * z + ph)
        return y

    def slope(self, x, z) -> tuple[np.ndarray, np.ndarray]:
        """(dy/dx, dy/dz) of the ground at world (x, z)."""
        x, z = np.asarray(x, np.float64), np.asarray(z, np.float64)
        gx = np.zeros(np.broadcast(x, z).shape)
        gz = np.zeros_like(gx)
        for kx, kz, a, ph in self.waves:
            c = a * np.cos(kx * x + kz * z + ph)
            gx, gz = gx - kx * c, gz - kz * c
        return gx, gz
