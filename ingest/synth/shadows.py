"""Shadows on the ground: each object's outline cast along the sun onto a map of the ground.

World frame as :mod:`.road` (x right, y down, z forward, metres). The map covers the road's
lookup grid at half its cell size (or its own size for long drives), holds 1 where the ground is
in an object's shadow and is blurred a little: soft edges, as a sun of finite size gives.
Shadows fall on the ground only (not on other objects).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ingest.synth.road import Road, sample
from ingest.synth.scenery import Scenery

MAX_CELLS = 8_000_000


@dataclass(frozen=True)
class ShadowMap:
    """Light lost to shadows, in [0, 1], over a grid of the ground (cell (0, 0)'s corner at
    ``origin``): objects' shadows and cloud shadows together, so a frame looks it up once."""

    dark: np.ndarray  # (rows, cols) float32 fraction of light lost, rows = z
    origin: np.ndarray  # (2,) world (x, z), m
    cell: float  # m

    @classmethod
    def cast(cls, sc: Scenery, road: Road, sun: np.ndarray, strength: float,
             clouds: np.ndarray, cloud_strength: float) -> ShadowMap:  # fmt: skip
        """Objects' shadows (darkening ``strength``) and cloud shadows (``cloud_strength``;
        ``clouds`` is the world's cloud noise tile, ~100 m blobs on the ground)."""
        rows, cols = road.nearest.shape
        cell = road.cell / 2 if rows * cols * 4 <= MAX_CELLS else road.cell
        k = road.cell / cell
        cover = np.zeros((int(rows * k), int(cols * k)), np.uint8)
        d = -np.asarray(sun, np.float64)  # light travels away from the sun (down: d_y > 0)
        for o in range(len(sc.radius)):
            pts = sc.corners[sc.start[o] : sc.start[o + 1]].reshape(-1, 3)
            y0 = pts[:, 1].max()  # the object's foot
            # Each corner slides along the light down to the foot's height.
            t = (y0 - pts[:, 1]) / max(d[1], 0.05)
            xz = pts[:, [0, 2]] + t[:, None] * d[[0, 2]]
            uv = (xz - road.origin) / cell
            hull = cv2.convexHull(np.rint(uv * 16).astype(np.int32))
            cv2.fillConvexPoly(cover, hull, 255, cv2.LINE_AA, 4)
        cover = cv2.GaussianBlur(cover, (0, 0), max(0.35 / cell, 0.5))
        light = 1.0 - strength * cover.astype(np.float32) * np.float32(1 / 255)
        if cloud_strength > 0:
            gx = road.origin[0] + (np.arange(cover.shape[1]) + 0.5) * cell
            gz = road.origin[1] + (np.arange(cover.shape[0]) + 0.5) * cell
            u, v = np.meshgrid(np.mod(gx * 0.3, 256), np.mod(gz * 0.3, 256))
            cov = sample(clouds, u.ravel(), v.ravel()).reshape(u.shape)
            x = np.clip(0.8 * (cov - 0.3), 0.0, 1.0)
            light *= 1.0 - cloud_strength * x * x * (3.0 - 2.0 * x)
        return cls((1.0 - light).astype(np.float32), road.origin.copy(), cell)

    def at(self, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Light lost at world (x, z) (1-D arrays); 0 off the map."""
        u = (x - self.origin[0]) / self.cell - 0.5
        v = (z - self.origin[1]) / self.cell - 0.5
        return sample(self.dark, u, v, cv2.BORDER_CONSTANT)
