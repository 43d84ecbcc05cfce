"""A tunnel on the drive: concrete walls and a lit ceiling over a stretch of road.

World frame as :mod:`.road` (x right, y down, z forward, metres; ``s`` = arc length along the
road centreline). The tunnel is built from 4 m pieces, each three convex blocks (left wall,
right wall, roof slab), so back-face culling and the painter's algorithm draw it like any other
object. Faces inside the tunnel are not sunlit: they carry a fixed shading (walls dim, the
ceiling's lamps bright), and the ground between the walls is darkened with pools of lamp light.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ingest.synth.road import EXTEND_M, Road
from ingest.synth.scenery import CONCRETE, TUNNEL_ROOF, Scenery, _Builder, _rect

PIECE_M = 4.0  # m between pieces (each is a little longer, so curves leave no gaps)
WALL_M = 2.5  # wall thickness, m
HEIGHT_M = 5.5  # ceiling above the road, m
ROOF_M = 2.0  # roof slab thickness, m
WALL_LIGHT = 0.3  # shading of the inner wall faces (sun-lit faces are 0.62-1.12)
ROOF_LIGHT = 0.9  # the ceiling texture is dark with bright lamp strips: this is their glow
GROUND_LIGHT = 0.22  # the road between the walls, away from lamps
LAMP_POOL = 0.22  # extra light under each lamp
LAMP_M = 8.0  # m between lamps


@dataclass(frozen=True)
class Tunnel:
    """A tunnel from arc length ``s0`` to ``s1`` (m) whose inner walls stand ``inner`` m to
    either side of the centreline."""

    s0: float
    s1: float
    inner: float

    @classmethod
    def place(cls, road: Road, rng: np.random.Generator, length_m: float) -> Tunnel | None:
        """A tunnel over the driven part of ``road`` (None if the drive is too short)."""
        driven = road.s[-1] - 2 * EXTEND_M
        if driven < 40.0:
            return None
        s0 = EXTEND_M + rng.uniform(0.05, 0.5) * driven
        return cls(float(s0), float(s0 + length_m), road.half_width + road.shoulder + 0.4)

    def inside(self, s: np.ndarray, lat: np.ndarray) -> np.ndarray:
        """Which ground points (arc length, lateral offset) lie under the roof."""
        return (s >= self.s0) & (s <= self.s1) & (np.abs(lat) < self.inner)

    def ground_light(self, s: np.ndarray) -> np.ndarray:
        """Light factor on the tunnel floor at arc length ``s``: dim, brighter under lamps."""
        pool = np.cos(np.pi * (s - self.s0) / LAMP_M) ** 8
        return (GROUND_LIGHT + LAMP_POOL * pool).astype(np.float32)

    def darkness(self, s: float) -> float:
        """How much of the view is tunnel for a camera at arc length ``s`` (0 outside, 1 deep
        inside): the view darkens over the last 30 m before the portal, brightens near the end."""
        into = np.clip((s - self.s0 + 30.0) / 45.0, 0.0, 1.0)
        out = np.clip((self.s1 - s) / 25.0, 0.0, 1.0)
        return float(min(into, out))

    def build(self, road: Road, variant: int) -> tuple[Scenery, set[tuple[int, int]]]:
        """The tunnel's blocks and the 1 m cells they stand on (no other object goes there)."""
        b = _Builder()
        cells: set[tuple[int, int]] = set()
        outer = self.inner + WALL_M
        for s in np.arange(self.s0, self.s1, PIECE_M):
            j = min(int(np.searchsorted(road.s, s + PIECE_M / 2)), len(road.s) - 1)
            t = road.t[j]
            right = np.array([t[1], -t[0]])
            y0 = float(road.ground_height(road.c[j, :1], road.c[j, 1:])[0])
            half = PIECE_M / 2 + 0.35
            for side in (-1.0, 1.0):
                c = road.c[j] + side * (self.inner + WALL_M / 2) * right
                first = len(b.faces)
                b.begin()
                b.prism(_rect(*c, t, half, WALL_M / 2), _rect(*c, t, half, WALL_M / 2), y0 + 0.3,
                        y0 - HEIGHT_M, (CONCRETE, CONCRETE), variant, (4.0, 2.75))  # fmt: skip
                b.end()
                _light_inner(b, first, -side * right, WALL_LIGHT)
                for k in np.linspace(-half, half, 6):
                    for m in np.linspace(-WALL_M / 2, WALL_M / 2, 3):
                        p = c + k * t + m * right
                        cells.add((int(np.floor(p[0])), int(np.floor(p[1]))))
            first = len(b.faces)
            roof = _rect(*road.c[j], t, half, outer)
            b.begin()
            b.prism(roof, roof, y0 - HEIGHT_M, y0 - HEIGHT_M - ROOF_M,
                    (CONCRETE, CONCRETE), variant, (4.0, 2.0), caps="both")  # fmt: skip
            b.end()
            _light_inner(b, first, None, ROOF_LIGHT)
            # The roof's underside carries the lamps: its own texture, across the road.
            b.faces[-1] = (b.faces[-1][0], TUNNEL_ROOF, variant, (1.0, 1.0))
        return b.build(), cells


def _light_inner(b: _Builder, first: int, towards: np.ndarray | None, light: float) -> None:
    """Give the faces from ``first`` that face the road (``towards``, x-z) or, with None, face
    down (a ceiling) a fixed shading ``light``."""
    for i in range(first, len(b.faces)):
        c = np.asarray(b.faces[i][0], np.float64)
        n = np.cross(c[1] - c[0], c[3] - c[0])
        n /= np.linalg.norm(n) + 1e-12
        if towards is None:
            hit = n[1] > 0.7
        else:
            hit = n[0] * towards[0] + n[2] * towards[1] > 0.7
        if hit:
            b.lights[i] = light
