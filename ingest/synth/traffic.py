"""Moving vehicles: oncoming traffic in the left lane, each with its own speed.

World frame as :mod:`.road`. A vehicle is (arc length at t = 0, speed, size, colour): at time t
it is at arc length ``s0 - speed * t`` (it drives towards decreasing s: oncoming), half a lane to
the left of the centreline, heading along the road, standing on the ground there. The camera's
path is generated without them: its pose never depends on the traffic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ingest.synth.raster import VIEW_M
from ingest.synth.road import Road
from ingest.synth.scenery import CAR_PAINT, GLASS, TYRE, Scenery, _Builder, _rect

SPEED = (6.0, 22.0)  # m/s
KINDS = (
    (4.2, 1.8, 1.45),
    (4.8, 1.9, 1.6),
    (9.0, 2.5, 3.2),
)  # car, van, lorry: length, width, height


@dataclass(frozen=True)
class Traffic:
    """Vehicles, one row each."""

    s0: np.ndarray  # (V,) arc length at t = 0, m
    speed: np.ndarray  # (V,) m/s towards decreasing s
    size: np.ndarray  # (V, 3) length, width, height, m
    variant: np.ndarray  # (V,) paint variant

    @classmethod
    def draw(cls, road: Road, rng: np.random.Generator, per_km: float, duration_s: float,
             n_variants: int) -> Traffic:  # fmt: skip
        """``per_km`` vehicles per km of road, spread so that some come by during the drive."""
        speed_max = SPEED[1]
        span = road.s[-1] + speed_max * duration_s  # vehicles enter from beyond the far end
        n = int(rng.poisson(per_km * span / 1000.0))
        kind = rng.choice(len(KINDS), n, p=[0.7, 0.2, 0.1])
        size = np.array(KINDS)[kind] * rng.uniform(0.92, 1.08, (n, 1))
        return cls(
            rng.uniform(0.0, span, n), rng.uniform(*SPEED, n), size.reshape(n, 3),
            rng.integers(n_variants, size=n),
        )  # fmt: skip

    def __len__(self) -> int:
        return len(self.s0)

    def positions(self, t: float, road: Road) -> tuple[np.ndarray, np.ndarray]:
        """(indices of vehicles on the road at time ``t`` s, their (x, z) centres)."""
        s = self.s0 - self.speed * t
        on = np.flatnonzero((s > 0.0) & (s < road.s[-1]))
        j = np.clip(np.searchsorted(road.s, s[on]), 0, len(road.s) - 1)
        tang = road.t[j]
        left = np.stack([-tang[:, 1], tang[:, 0]], axis=1)
        return on, road.c[j] + 0.5 * road.lane_width * left

    def scenery(self, t: float, road: Road, cam: np.ndarray) -> Scenery:
        """The vehicles at time ``t`` (s) within view range of the camera at ``cam`` (x, y, z)."""
        on, xz = self.positions(t, road)
        near = np.hypot(xz[:, 0] - cam[0], xz[:, 1] - cam[2]) < VIEW_M
        b = _Builder()
        for i, (cx, cz) in zip(on[near].tolist(), xz[near].tolist(), strict=True):
            s = self.s0[i] - self.speed[i] * t
            j = min(int(np.searchsorted(road.s, s)), len(road.s) - 1)
            heading = -road.t[j]
            length, width, height = self.size[i]
            var = int(self.variant[i])
            y0 = float(road.ground_height(np.array([cx]), np.array([cz]))[0])
            b.begin()
            foot = _rect(cx, cz, heading, length / 2, width / 2)
            wheels = y0 - 0.35
            b.prism(foot, foot, y0, wheels, (TYRE, TYRE), var, (1.0, 1.0))
            body_top = y0 - 0.55 * height if length < 6 else y0 - height
            b.prism(foot, foot, wheels, body_top, (CAR_PAINT, CAR_PAINT), var, (10, 10))
            if length < 6:  # a cabin on cars and vans
                cab = _rect(cx, cz, heading, length * 0.3, width * 0.44)
                b.prism(cab, cab, body_top, y0 - height, (GLASS, CAR_PAINT), var, (10, 10))
            b.end()
        return b.build()
