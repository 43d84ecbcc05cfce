"""A procedural driving world laid around a camera trajectory.

:meth:`World.build` turns camera-to-world poses (KITTI frame: x right, y down, z forward, metres)
and a seed into everything the renderer needs: the road under the path (:mod:`.road`), objects
beside it (:mod:`.scenery`), a texture library, ground/sky colours and a sun direction. The same
poses and seed always give the same world.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ingest.errors import IngestError
from ingest.synth import textures as tx
from ingest.synth.road import Road
from ingest.synth.scenery import (
    BARK,
    BRICK,
    CAR_PAINT,
    FACADE,
    GLASS,
    LEAVES,
    METAL,
    N_TEXTURES,
    PLANK,
    ROOF,
    SIGN,
    Scenery,
    place_scenery,
)

N_VARIANTS = 4  # images per texture kind
OCTAVES_M = (24.0, 6.0, 1.5, 0.4, 0.1)  # ground texture wavelengths, m (coarse to fine)


@dataclass
class Palette:
    """Colours (RGB in [0, 1]) and lighting of one world."""

    asphalt: np.ndarray
    gravel: np.ndarray
    grass: np.ndarray
    dirt: np.ndarray
    marking: np.ndarray
    sky_zenith: np.ndarray
    sky_horizon: np.ndarray
    hills_far: np.ndarray
    hills_near: np.ndarray
    sun: np.ndarray  # (3,) unit vector towards the sun, world frame (y down: sun has y < 0)
    fog_m: float  # distance at which 63 % of the colour is haze


@dataclass
class World:
    """Everything static in a synthetic sequence. Build with :meth:`World.build`."""

    seed: int
    road: Road
    scenery: Scenery
    palette: Palette
    octaves: list[np.ndarray]  # band-limited noise tiles, one per entry of OCTAVES_M
    clouds: np.ndarray  # (n, n) float32 cloud cover noise, tiles over sky directions
    hills: np.ndarray  # (2, K, 3) rows of (frequency, amplitude rad, phase) per hill layer
    library: list[list[list[np.ndarray]]]  # [texture id][variant] -> mip chain of RGB tiles

    @classmethod
    def build(cls, poses: np.ndarray, seed: int) -> World:
        """Lay a world around ``poses`` ((N, 4, 4) camera-to-world, N >= 1)."""
        poses = np.asarray(poses, dtype=np.float64)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) < 1:
            raise IngestError(
                f"World.build: poses must be (N, 4, 4) with N >= 1, got {poses.shape}"
            )
        if not np.all(np.isfinite(poses)):
            raise IngestError("World.build: poses contain NaN or infinity")
        seeds = np.random.SeedSequence([int(seed), 0x776F726C64]).spawn(5)  # 'world' streams
        rng_road, rng_tex, rng_obj, rng_pal, rng_sky = (np.random.default_rng(s) for s in seeds)
        road = Road.from_poses(poses, rng_road)
        library = _library(rng_tex)
        octaves = [tx.band_noise(rng_tex) for _ in OCTAVES_M]
        clouds = tx.smooth_noise(rng_sky, (256, 256), 6.0)
        clouds = clouds + 0.5 * tx.smooth_noise(rng_sky, (256, 256), 2.0)
        scenery = place_scenery(road, rng_obj, N_VARIANTS)
        return cls(
            int(seed), road, scenery, _palette(rng_pal), octaves, clouds, _hills(rng_sky), library
        )


def _palette(rng: np.random.Generator) -> Palette:
    def jitter(rgb, amount=0.08):
        return np.clip(np.asarray(rgb) * rng.uniform(1 - amount, 1 + amount, 3), 0, 1)

    sun_el = rng.uniform(np.radians(20), np.radians(60))
    sun_az = rng.uniform(0, 2 * np.pi)
    sun = np.array(
        [np.cos(sun_el) * np.sin(sun_az), -np.sin(sun_el), np.cos(sun_el) * np.cos(sun_az)]
    )
    horizon = jitter((0.78, 0.84, 0.9), 0.05)
    return Palette(
        asphalt=jitter((0.36, 0.36, 0.37)) * rng.uniform(0.8, 1.15),
        gravel=jitter((0.55, 0.5, 0.43)),
        grass=jitter((0.3, 0.42, 0.17), 0.15),
        dirt=jitter((0.45, 0.38, 0.27), 0.12),
        marking=jitter((0.9, 0.9, 0.88), 0.03),
        sky_zenith=jitter((0.3, 0.5, 0.85), 0.1),
        sky_horizon=horizon,
        hills_far=0.55 * horizon + 0.45 * jitter((0.45, 0.52, 0.6)),
        hills_near=0.35 * horizon + 0.65 * jitter((0.25, 0.33, 0.22), 0.15),
        sun=sun,
        fog_m=float(rng.uniform(250.0, 450.0)),
    )


def _hills(rng: np.random.Generator) -> np.ndarray:
    """Two skyline layers as sums of sinusoids in azimuth (periodic: integer frequencies)."""
    layers = []
    for base, amp, fmax in ((0.025, 0.02, 12), (0.008, 0.012, 60)):
        f = np.arange(1, fmax + 1, dtype=np.float64)
        a = amp * rng.uniform(0.3, 1.0, fmax) / f**0.8
        rows = np.stack([f, a, rng.uniform(0, 2 * np.pi, fmax)], axis=1)
        rows = np.vstack([[0.0, base, np.pi / 2], rows])  # the constant term: mean height
        layers.append(rows)
    k = max(len(layer) for layer in layers)
    return np.stack([np.pad(layer, ((0, k - len(layer)), (0, 0))) for layer in layers])


def _library(rng: np.random.Generator) -> list[list[list[np.ndarray]]]:
    makers = {
        FACADE: tx.facade,
        BRICK: tx.bricks,
        PLANK: tx.planks,
        BARK: tx.bark,
        LEAVES: tx.foliage,
        METAL: tx.metal,
        SIGN: tx.sign,
        CAR_PAINT: lambda r: tx.paint(
            r.choice(
                [
                    (0.7, 0.1, 0.1),
                    (0.15, 0.2, 0.5),
                    (0.85, 0.85, 0.85),
                    (0.1, 0.1, 0.1),
                    (0.5, 0.5, 0.52),
                    (0.2, 0.35, 0.25),
                ]
            )
            * r.uniform(0.8, 1.1)
        ),
        GLASS: lambda r: tx.paint((0.12, 0.14, 0.18)),
        ROOF: lambda r: tx.paint(
            r.choice([(0.35, 0.2, 0.15), (0.3, 0.3, 0.32), (0.45, 0.42, 0.4)])
        ),
    }
    assert len(makers) == N_TEXTURES
    return [[tx.mip_chain(makers[k](rng)) for _ in range(N_VARIANTS)] for k in range(N_TEXTURES)]
