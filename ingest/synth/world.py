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
from ingest.synth.randomise import Look
from ingest.synth.road import CAMERA_HEIGHT, Road
from ingest.synth.scenery import (
    BARK,
    BRICK,
    CAR_PAINT,
    FACADE,
    GLASS,
    LEAVES,
    METAL,
    N_CLASSIC_TEXTURES,
    N_TEXTURES,
    PLANK,
    ROOF,
    SIGN,
    Scenery,
    merge,
    place_scenery,
)
from ingest.synth.shadows import ShadowMap
from ingest.synth.terrain import Terrain
from ingest.synth.traffic import Traffic
from ingest.synth.tunnel import Tunnel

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
    soil_bias: float = 0.0  # shifts the grass/dirt mix (+ more dirt)
    centre_line: str = "dashed"  # dashed (white, 3 m on, 6 m off) or double (two solid lines)
    edge_lines: bool = True
    joints_m: float = 0.0  # m between transverse slab joints (concrete), 0: none
    cloud_shadow: float = 0.0  # darkening of the ground under cloud shadows
    object_shadow: float = 0.0  # darkening of the ground in objects' shadows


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
    look: Look | None = None  # what the world was drawn from; None: the original world
    tunnel: Tunnel | None = None
    traffic: Traffic | None = None
    shadows: ShadowMap | None = None

    @classmethod
    def build(
        cls,
        poses: np.ndarray,
        seed: int,
        look: Look | None = None,
        terrain: Terrain | None = None,
        duration_s: float | None = None,
    ) -> World:
        """Lay a world around ``poses`` ((N, 4, 4) camera-to-world, N >= 1).

        Without ``look``: the original world (one palette family, no tunnels, traffic or
        shadows, the camera 1.65 m above the road). With it: the look's families, lighting,
        object set, tunnel, traffic (over ``duration_s`` seconds, default N / 10 Hz) and camera
        height. ``terrain``: the hills a generated drive went over (None: heights from the path).
        """
        poses = np.asarray(poses, dtype=np.float64)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) < 1:
            raise IngestError(
                f"World.build: poses must be (N, 4, 4) with N >= 1, got {poses.shape}"
            )
        if not np.all(np.isfinite(poses)):
            raise IngestError("World.build: poses contain NaN or infinity")
        seeds = np.random.SeedSequence([int(seed), 0x776F726C64]).spawn(8)  # 'world' streams
        rng_road, rng_tex, rng_obj, rng_pal, rng_sky, rng_more, rng_tun, rng_car = (
            np.random.default_rng(s) for s in seeds
        )
        height = CAMERA_HEIGHT if look is None else look.camera_height_m
        road = Road.from_poses(poses, rng_road, height, terrain)
        library = _library(rng_tex)
        octaves = [tx.band_noise(rng_tex) for _ in OCTAVES_M]
        library += _more_textures(rng_more)
        clouds = tx.smooth_noise(rng_sky, (256, 256), 6.0)
        clouds = clouds + 0.5 * tx.smooth_noise(rng_sky, (256, 256), 2.0)
        if look is None:
            scenery = place_scenery(road, rng_obj, N_VARIANTS)
            return cls(
                int(seed), road, scenery, _palette(rng_pal), octaves, clouds, _hills(rng_sky),
                library,
            )  # fmt: skip
        tunnel = Tunnel.place(road, rng_tun, look.tunnel_m) if look.tunnel else None
        walls, cells = tunnel.build(road, 0) if tunnel else (None, set())
        scenery = place_scenery(
            road, rng_obj, N_VARIANTS, look.objects, cells, look.object_setback_m,
            look.object_density,
        )  # fmt: skip
        palette = _palette_of(rng_pal, look)
        shadows = ShadowMap.cast(
            scenery, road, palette.sun, look.object_shadow, clouds, look.cloud_shadow
        )
        if walls is not None:
            scenery = merge(scenery, walls)
        duration = len(poses) / 10.0 if duration_s is None else duration_s
        traffic = Traffic.draw(road, rng_car, look.traffic_per_km, duration, N_VARIANTS)
        return cls(int(seed), road, scenery, palette, octaves, clouds, _hills(rng_sky), library,
                   look, tunnel, traffic, shadows)  # fmt: skip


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
    assert len(makers) == N_CLASSIC_TEXTURES
    return [
        [tx.mip_chain(makers[k](rng)) for _ in range(N_VARIANTS)] for k in range(N_CLASSIC_TEXTURES)
    ]


def _more_textures(rng: np.random.Generator) -> list[list[list[np.ndarray]]]:
    """Textures NEEDLES..TYRE (held-out objects, tunnels, traffic), from a stream of their own
    so the original world's textures stay what they were."""
    makers = [tx.needles, tx.rock, tx.corrugated, tx.concrete, tx.tunnel_roof,
              lambda r: tx.paint((0.06, 0.06, 0.065))]  # fmt: skip
    assert len(makers) == N_TEXTURES - N_CLASSIC_TEXTURES
    return [[tx.mip_chain(make(rng)) for _ in range(N_VARIANTS)] for make in makers]


# name: (grass or sand RGB, dirt or rock RGB, soil bias)
GROUNDS = {
    "meadow": ((0.3, 0.42, 0.17), (0.45, 0.38, 0.27), 0.0),
    "farmland": ((0.36, 0.4, 0.18), (0.42, 0.31, 0.21), 0.3),
    "dry_grass": ((0.55, 0.5, 0.3), (0.5, 0.42, 0.3), -0.1),
    "desert": ((0.78, 0.64, 0.44), (0.58, 0.44, 0.32), -0.05),
    "snow": ((0.9, 0.92, 0.96), (0.5, 0.5, 0.53), -0.35),
}
# name: (surface RGB, marking RGB, centre line, edge lines, joints m)
ROADS = {
    "asphalt": ((0.36, 0.36, 0.37), (0.9, 0.9, 0.88), "dashed", True, 0.0),
    "worn_asphalt": ((0.46, 0.45, 0.43), (0.8, 0.8, 0.76), "dashed", False, 0.0),
    "concrete": ((0.63, 0.62, 0.59), (0.92, 0.92, 0.9), "dashed", True, 6.0),
    "red_asphalt": ((0.46, 0.3, 0.26), (0.88, 0.72, 0.15), "double", True, 0.0),
}


def _palette_of(rng: np.random.Generator, look: Look) -> Palette:
    """The palette of a drawn look: its ground and road families, sun and fog."""

    def jitter(rgb, amount=0.08):
        return np.clip(np.asarray(rgb) * rng.uniform(1 - amount, 1 + amount, 3), 0, 1)

    grass, dirt, bias = GROUNDS[look.ground]
    surface, marking, centre, edges, joints = ROADS[look.road]
    el, az = np.radians(look.sun_elevation_deg), np.radians(look.sun_azimuth_deg)
    sun = np.array([np.cos(el) * np.sin(az), -np.sin(el), np.cos(el) * np.cos(az)])
    horizon = jitter((0.78, 0.84, 0.9), 0.05)
    return Palette(
        asphalt=jitter(surface) * rng.uniform(0.85, 1.15),
        gravel=jitter((0.55, 0.5, 0.43)),
        grass=jitter(grass, 0.12),
        dirt=jitter(dirt, 0.12),
        marking=jitter(marking, 0.03),
        sky_zenith=jitter((0.3, 0.5, 0.85), 0.12),
        sky_horizon=horizon,
        hills_far=0.55 * horizon + 0.45 * jitter((0.45, 0.52, 0.6)),
        hills_near=0.35 * horizon + 0.65 * jitter(0.6 * np.asarray(grass) + 0.1, 0.15),
        sun=sun,
        fog_m=float(look.fog_m),
        soil_bias=bias,
        centre_line=centre,
        edge_lines=edges,
        joints_m=joints,
        cloud_shadow=float(look.cloud_shadow),
        object_shadow=float(look.object_shadow),
    )
