"""Domain randomisation: one :class:`Look` per sequence, drawn from (seed, world family).

A model trained on one fixed synthetic world learns that world's look and speed, not motion.
Every sequence therefore draws its own textures, object set, lighting, weather, sensor, camera
mount, intrinsics and driving style from a :class:`Family` of ranges. Two families exist:

* ``train`` (:data:`TRAIN`): what training sequences draw from;
* ``heldout`` (:data:`HELDOUT`): a world family training never sees, with its own ground and road
  texture families, its own object kinds and a camera outside training's range (mounted higher,
  with a wider lens and a steeper pitch), for testing generalisation.

Shared weather and sensor ranges (fog, noise, blur, JPEG) are the same in both: they are
nuisances, not what tells the families apart. The draw is a pure function of (seed, family);
:meth:`Look.to_json` is what the sequence's metadata records.

Frames and units: angles in degrees in the record (radians in code that uses them), lengths in
metres, speeds in m/s, ``noise`` in 8-bit grey levels (std), exposure as a linear gain.
"""

from __future__ import annotations

from dataclasses import MISSING, asdict, dataclass, fields, replace

import numpy as np

from core.camera import kitti_intrinsics
from ingest.errors import IngestError

Range = tuple[float, float]


@dataclass(frozen=True)
class Family:
    """The ranges a world family draws from. Ranges are (low, high), uniform unless noted."""

    name: str
    grounds: tuple[str, ...]  # ground texture families (render.GROUNDS)
    roads: tuple[str, ...]  # road surface + marking families (render.ROADS)
    object_sets: tuple[str, ...]  # roadside object sets (scenery.OBJECT_SETS)
    camera_height_m: Range  # optical centre above the road surface, m
    pitch_deg: Range  # |mount pitch|, degrees; the sign is drawn (+ = looking down)
    roll_deg: Range  # |mount roll|, degrees; the sign is drawn (+ = clockwise, seen from behind)
    focal_scale: Range  # fx, fy as a multiple of the KITTI camera's at the frame size
    principal_offset: float  # |cx, cy offset| from KITTI's, as a fraction of width / height
    max_speed: Range = (8.0, 30.0)  # m/s: the fastest the car goes in the sequence
    stop_probability: Range = (0.1, 0.35)  # share of speed segments that are a full stop
    stop_s: Range = (1.5, 6.0)  # s: typical length of a stop (standstill)
    min_radius_m: Range = (7.0, 14.0)  # tightest turn of the sequence, m
    max_grade: Range = (0.0, 0.1)  # steepest hill, rise over run
    traffic_per_km: Range = (0.0, 30.0)  # oncoming vehicles per km of road
    tunnel_probability: float = 0.35  # chance of one tunnel on the drive
    tunnel_m: Range = (60.0, 220.0)  # tunnel length, m
    sun_elevation_deg: Range = (12.0, 65.0)
    exposure: Range = (0.7, 1.35)  # linear gain of the whole frame
    exposure_drift: Range = (0.0, 0.12)  # amplitude of slow gain changes (auto-exposure hunting)
    fog_m: Range = (70.0, 600.0)  # distance at which 63 % of the colour is haze (log-uniform)
    noise: Range = (0.4, 4.0)  # sensor noise std, 8-bit grey levels
    shutter_ms: Range = (0.0, 12.0)  # exposure time: motion blur along the image motion
    vignette: Range = (0.0, 0.35)  # brightness lost at the image corners (fraction)
    jpeg_quality: Range = (55.0, 95.0)  # integer quality of the frame's JPEG round trip
    cloud_shadow: Range = (0.0, 0.45)  # darkening under cloud shadows on the ground
    object_shadow: Range = (0.25, 0.6)  # darkening in the shadows of trees and buildings
    # Chance that the drive starts standing (waiting at a junction, then pulling away). Drives
    # all started rolling and stops come only after a 4-12 s speed segment, so short training
    # drives held almost no standstill (3 % of the demo's pairs, 0 % at 80 frames, against 27 %
    # of its 800-frame logs) and a model never saw a standing car: it read 0.75 m a pair there.
    start_at_rest: float = 0.35
    # How far the roadside stands back and how dense it is (issue 26): with objects always at
    # the kerb, the flow of near objects can tell a network its speed, and a world whose
    # objects stand elsewhere reads as another speed. Drawn per sequence from kerbside (0 m) to
    # open fields (45 m beyond each kind's own offsets) and log-uniform in density
    # (TRAIN_ROADSIDE), the cue of speed left is the ground plane at the camera's height. The
    # train and held-out families keep (0, 0) and (1, 1): they render as before.
    object_setback_m: Range = (0.0, 0.0)  # extra metres off the road edge, every kind but cars
    object_density: Range = (1.0, 1.0)  # multiple of every kind's density (log-uniform)


TRAIN = Family(
    name="train",
    grounds=("meadow", "farmland", "dry_grass"),
    roads=("asphalt", "worn_asphalt", "concrete"),
    object_sets=("suburb", "rural", "city"),
    camera_height_m=(1.2, 2.0),
    pitch_deg=(0.0, 3.0),
    roll_deg=(0.0, 1.5),
    focal_scale=(0.8, 1.25),
    principal_offset=0.03,
)

# The train family with the roadside drawn too (issue 26 item 4): objects from the kerb to open
# fields, x0.3-2 as dense. Its name, and so every other draw, is the train family's: a drive
# differs from its train twin in where its objects stand and how many there are. Not the
# default: at 10 epochs of the long recipe it trained worse on validation and on the held-out
# family (docs/training.md, "Learning motion, not looks").
TRAIN_ROADSIDE = replace(TRAIN, object_setback_m=(0.0, 45.0), object_density=(0.3, 2.0))

HELDOUT = Family(
    name="heldout",
    grounds=("desert", "snow"),
    roads=("red_asphalt",),
    object_sets=("highland",),
    camera_height_m=(2.15, 2.6),  # a van or a truck cab
    pitch_deg=(3.5, 6.0),
    roll_deg=(1.6, 2.5),
    focal_scale=(0.58, 0.72),  # a wider lens than any training camera
    principal_offset=0.05,
)

FAMILIES = {"train": TRAIN, "heldout": HELDOUT, "train-roadside": TRAIN_ROADSIDE}
"""The families by ``--world`` name (``train-roadside`` draws under the train family's name)."""


@dataclass(frozen=True)
class Look:
    """Everything a sequence drew (see :class:`Family` for units); recorded in its metadata."""

    world: str  # family name
    seed: int
    ground: str
    road: str
    objects: str
    camera_height_m: float
    pitch_deg: float  # + = camera looks down
    roll_deg: float
    focal_scale: float
    principal_offset: tuple[float, float]  # (dx / width, dy / height) added to KITTI's cx, cy
    max_speed: float
    stop_probability: float
    stop_s: float  # typical standstill; each stop lasts 0.5-1.5 times this
    min_radius_m: float
    max_grade: float
    traffic_per_km: float
    tunnel: bool
    tunnel_m: float
    sun_elevation_deg: float
    sun_azimuth_deg: float
    white_balance: tuple[float, float, float]  # RGB gains of the camera
    exposure: float
    exposure_drift: float
    fog_m: float
    noise: float
    shutter_ms: float
    vignette: float
    jpeg_quality: int
    cloud_shadow: float
    object_shadow: float
    starts_at_rest: bool = False  # drawn last: the fields above keep their draws
    look_seed: int | None = None  # with a look pool (draw_look's looks): the seed it came from
    # drawn after starts_at_rest (the fields above keep their draws); records from before they
    # existed load at the values that place objects as then
    object_setback_m: float = 0.0
    object_density: float = 1.0

    def intrinsics(self, width: int, height: int) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) in pixels at ``width`` x ``height``: the lens this sequence uses."""
        fx, fy, cx, cy = kitti_intrinsics(width, height)
        dx, dy = self.principal_offset
        s = self.focal_scale
        return fx * s, fy * s, cx + dx * width, cy + dy * height

    def to_json(self) -> dict:
        """The record as JSON values (tuples become lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_json(cls, d: dict) -> Look:
        names = {f.name for f in fields(cls)}
        defaults = {f.name for f in fields(cls) if f.default is not MISSING}
        missing = names - d.keys() - defaults  # records from before a defaulted field existed
        if missing:
            raise IngestError(f"Look.from_json: missing field(s) {sorted(missing)}")
        return cls(
            **{k: tuple(v) if isinstance(v, list) else v for k, v in d.items() if k in names}
        )


def family(name: str) -> Family:
    """The family called ``name`` (train or heldout)."""
    if name not in FAMILIES:
        raise IngestError(f"unknown world family {name!r}; choose one of {sorted(FAMILIES)}")
    return FAMILIES[name]


# The fields a look pool shares (draw_look's ``looks``): what the scene and camera look like.
# The drive (speeds, stops, turns, hills) and the tunnel stay each sequence's own.
APPEARANCE = ("ground", "road", "objects", "camera_height_m", "pitch_deg", "roll_deg",
              "focal_scale", "principal_offset", "traffic_per_km", "sun_elevation_deg",
              "sun_azimuth_deg", "white_balance", "exposure", "exposure_drift", "fog_m", "noise",
              "shutter_ms", "vignette", "jpeg_quality", "cloud_shadow", "object_shadow",
              "object_setback_m", "object_density")  # fmt: skip


def draw_look(seed: int, world: str = "train", looks: int | None = None) -> Look:
    """The look of the sequence with ``seed`` in family ``world``: same inputs, same look.

    ``looks``: a pool of that many looks. The sequence keeps its own drive and tunnel but takes
    the :data:`APPEARANCE` of seed ``seed % looks``: a few looks over many drives, which a short
    run learns motion through (docs/training.md, "A pool of looks"); None: every seed its own.
    """
    look = _draw(seed, world)
    if looks is None:
        return look
    if int(looks) < 1:
        raise IngestError(f"draw_look: looks must be >= 1, got {looks}")
    pooled = int(seed) % int(looks)
    base = _draw(pooled, world)
    return replace(look, **{k: getattr(base, k) for k in APPEARANCE}, look_seed=pooled)


def _draw(seed: int, world: str) -> Look:
    fam = family(world)
    # The family's name is part of the stream: seed 3 in heldout is not seed 3 in train.
    tag = int.from_bytes(fam.name.encode(), "little")
    rng = np.random.default_rng([int(seed), 0x6C6F6F6B, tag])  # 'look'

    def u(r: Range) -> float:
        return float(rng.uniform(*r))

    def signed(r: Range) -> float:
        return float(rng.choice([-1.0, 1.0]) * rng.uniform(*r))

    return Look(
        world=fam.name,
        seed=int(seed),
        ground=str(rng.choice(fam.grounds)),
        road=str(rng.choice(fam.roads)),
        objects=str(rng.choice(fam.object_sets)),
        camera_height_m=u(fam.camera_height_m),
        pitch_deg=signed(fam.pitch_deg),
        roll_deg=signed(fam.roll_deg),
        focal_scale=u(fam.focal_scale),
        principal_offset=(
            u((-fam.principal_offset, fam.principal_offset)),
            u((-fam.principal_offset, fam.principal_offset)),
        ),
        max_speed=u(fam.max_speed),
        stop_probability=u(fam.stop_probability),
        stop_s=u(fam.stop_s),
        min_radius_m=u(fam.min_radius_m),
        max_grade=u(fam.max_grade),
        traffic_per_km=u(fam.traffic_per_km),
        tunnel=bool(rng.uniform() < fam.tunnel_probability),
        tunnel_m=u(fam.tunnel_m),
        sun_elevation_deg=u(fam.sun_elevation_deg),
        sun_azimuth_deg=u((0.0, 360.0)),
        white_balance=tuple(float(g) for g in rng.uniform(0.9, 1.1, 3)),
        exposure=u(fam.exposure),
        exposure_drift=u(fam.exposure_drift),
        fog_m=float(np.exp(rng.uniform(*np.log(fam.fog_m)))),
        noise=u(fam.noise),
        shutter_ms=u(fam.shutter_ms),
        vignette=u(fam.vignette),
        jpeg_quality=int(round(u(fam.jpeg_quality))),
        cloud_shadow=u(fam.cloud_shadow),
        object_shadow=u(fam.object_shadow),
        starts_at_rest=bool(rng.uniform() < fam.start_at_rest),
        object_setback_m=u(fam.object_setback_m),
        object_density=float(np.exp(rng.uniform(*np.log(fam.object_density)))),
    )
