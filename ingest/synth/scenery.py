"""Objects beside the road: buildings, trees, poles and signs, fences, hedges, parked cars.

Every object is a list of planar quads ("faces") in world coordinates (KITTI frame: x right,
y down, z forward, metres), grouped into convex parts listed in drawing order, so back-face
culling plus drawing parts in order is correct inside one object; objects are sorted by distance
at render time (painter's algorithm).

A face is stored as its corners ``(4, 3)`` in texture order (u, v) = (0, 0), (1, 0), (1, 1),
(0, 1), an outward normal, a texture id and how often the texture repeats along u and v.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ingest.synth.road import Road

# Texture ids (the renderer's library is indexed by them). The first ten are the original
# world's; the rest serve the held-out object set, tunnels and traffic.
FACADE, BRICK, PLANK, BARK, LEAVES, METAL, SIGN, CAR_PAINT, GLASS, ROOF = range(10)
NEEDLES, ROCK, CORRUGATED, CONCRETE, TUNNEL_ROOF, TYRE = range(10, 16)
N_CLASSIC_TEXTURES = 10
N_TEXTURES = 16


@dataclass
class Scenery:
    """All faces of all objects, flat arrays; object i owns faces ``start[i]:start[i + 1]``."""

    corners: np.ndarray  # (F, 4, 3) world, m
    normals: np.ndarray  # (F, 3) outward unit normals
    texture: np.ndarray  # (F,) int texture id
    variant: np.ndarray  # (F,) int: which of the texture's variants
    repeat: np.ndarray  # (F, 2) texture repeats along u, v
    centre: np.ndarray  # (O, 3) object centres, m
    radius: np.ndarray  # (O,) bounding-sphere radii, m
    start: np.ndarray  # (O + 1,) face offsets
    light: np.ndarray | None = None  # (F,) fixed shading of unlit faces (tunnels), NaN = sunlit


@dataclass
class _Builder:
    faces: list = field(default_factory=list)
    objects: list = field(default_factory=list)  # (first face, centre, radius)
    lights: dict = field(default_factory=dict)  # face index -> fixed shading

    def quad(self, corners, tex, variant, repeat):
        self.faces.append((corners, tex, variant, repeat))

    def begin(self):
        self._first = len(self.faces)

    def end(self):
        pts = np.array([p for f in self.faces[self._first :] for p in f[0]], np.float64)
        centre = 0.5 * (pts.min(0) + pts.max(0))
        self.objects.append(
            (self._first, centre, float(np.linalg.norm(pts - centre, axis=1).max()))
        )

    def prism(self, base, top, y0, y1, tex, variant, metres_per_tile=(1.0, 1.0), caps="top"):
        """A convex prism or frustum between x-z rings ``base`` (at y0, the bottom: larger y)
        and ``top`` (at y1). ``tex`` is one id or (sides, caps); ``caps``: top, bottom, both,
        none. Rings need an even number of corners (caps are split into quads)."""
        base, top = np.asarray(base, np.float64), np.asarray(top, np.float64)
        x, z = base[:, 0], base[:, 1]
        if np.sum(x * np.roll(z, -1) - np.roll(x, -1) * z) < 0:  # make the rings CCW in (x, z)
            base, top = base[::-1], top[::-1]
        side_tex, cap_tex = tex if isinstance(tex, tuple) else (tex, tex)
        k = len(base)
        height = abs(y0 - y1)
        for i in range(k):
            j = (i + 1) % k
            # Seen from outside: u runs along the ring, v from the top (0) to the bottom (1).
            c = [(*top[j], y1), (*top[i], y1), (*base[i], y0), (*base[j], y0)]
            width = np.linalg.norm(base[j] - base[i])
            rep = (max(width / metres_per_tile[0], 0.25), max(height / metres_per_tile[1], 0.25))
            self.quad([(p[0], p[2], p[1]) for p in c], side_tex, variant, rep)
        for which, ring, y, order in (("top", top, y1, 1), ("bottom", base, y0, -1)):
            if caps not in (which, "both"):
                continue
            idx = list(range(k))[::order]
            for i in range(1, k - 1, 2):  # a fan of quads from the first corner
                q = [idx[0], idx[i], idx[i + 1], idx[(i + 2) % k]]
                self.quad([(ring[m][0], y, ring[m][1]) for m in q], cap_tex, variant, (1.0, 1.0))

    def build(self) -> Scenery:
        if not self.faces:
            z = np.zeros
            return Scenery(
                z((0, 4, 3)),
                z((0, 3)),
                z(0, int),
                z(0, int),
                z((0, 2)),
                z((0, 3)),
                z(0),
                np.zeros(1, int),
            )
        corners, tex, var, rep = zip(*self.faces, strict=True)
        first, centre, radius = zip(*self.objects, strict=True)
        corners = np.array(corners, np.float64)
        normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 3] - corners[:, 0])
        normals /= np.linalg.norm(normals, axis=1, keepdims=True) + 1e-12
        light = None
        if self.lights:
            light = np.full(len(corners), np.nan)
            light[list(self.lights)] = list(self.lights.values())
        return Scenery(
            corners,
            normals,
            np.array(tex),
            np.array(var),
            np.array(rep, np.float64),
            np.array(centre),
            np.array(radius),
            np.r_[np.array(first), len(corners)],
            light,
        )


def _rect(cx, cz, heading, half_len, half_wid) -> np.ndarray:
    """Footprint corners (4, 2) of a rectangle whose long side follows ``heading`` (unit x-z)."""
    f = np.asarray(heading) * half_len
    r = np.array([heading[1], -heading[0]]) * half_wid  # right of heading
    c = np.array([cx, cz])
    return np.array([c - f - r, c - f + r, c + f + r, c + f - r])


def _ring(cx, cz, radius, k=8, phase=0.0) -> np.ndarray:
    a = phase + np.arange(k) * 2 * np.pi / k
    return np.stack([cx + radius * np.cos(a), cz + radius * np.sin(a)], axis=1)


# name: (spacing m, min offset m, max offset m beyond the road edge), per side of the road
KINDS = {
    "building": (22.0, 6.0, 40.0),
    "tree": (9.0, 1.5, 45.0),
    "pole": (30.0, 0.4, 1.5),
    "sign": (70.0, 0.4, 1.2),
    "fence": (35.0, 0.8, 4.0),
    "hedge": (45.0, 1.0, 8.0),
    "car": (40.0, -0.3, 0.4),
    "block": (25.0, 10.0, 60.0),
    # the held-out family's own kinds
    "conifer": (8.0, 1.0, 45.0),
    "rock": (14.0, 0.5, 35.0),
    "container": (28.0, 2.0, 30.0),
    "pylon": (55.0, 2.0, 25.0),
}
CLASSIC = ("building", "tree", "pole", "sign", "fence", "hedge", "car", "block")

# Object sets: kind -> density factor. Training draws from the first three; "highland" (the
# held-out family's) shares no kind with them.
OBJECT_SETS = {
    "classic": dict.fromkeys(CLASSIC, 1.0),
    "suburb": {"building": 1.0, "tree": 1.2, "pole": 1.0, "sign": 1.0, "fence": 1.3,
               "hedge": 1.3, "car": 1.3},
    "rural": {"tree": 1.6, "pole": 0.8, "sign": 0.6, "fence": 1.5, "hedge": 1.0, "block": 0.5},
    "city": {"building": 1.8, "block": 1.4, "pole": 1.5, "sign": 1.5, "car": 2.0, "tree": 0.4},
    "highland": {"conifer": 1.2, "rock": 1.2, "container": 1.0, "pylon": 1.0},
}  # fmt: skip


def place_scenery(
    road: Road,
    rng: np.random.Generator,
    n_variants: int,
    object_set: str = "classic",
    occupied: set[tuple[int, int]] | None = None,
    setback_m: float = 0.0,
    density_scale: float = 1.0,
) -> Scenery:
    """Scatter objects of ``object_set`` along both sides of the road, never on the asphalt, on
    each other or on the 1 m cells in ``occupied`` (a tunnel's walls).

    ``setback_m``: metres added to every kind's offset beyond the road edge (parked cars keep
    to the shoulder); ``density_scale``: a multiple of every kind's density. At 0 and 1 (the classic
    world, the held-out family) the draws and the scenery are as they always were."""
    b = _Builder()
    occupied = set() if occupied is None else set(occupied)
    edge = road.half_width + road.shoulder
    kinds = OBJECT_SETS[object_set]
    # Some worlds are leafier, some more built-up.
    density = rng.uniform(0.7, 1.3, len(kinds)) * np.array(list(kinds.values()))
    density = density * density_scale
    s_max = road.s[-1]
    for kind, dens in zip(kinds, density, strict=True):
        spacing, lo, hi = KINDS[kind]
        if kind != "car":
            lo, hi = lo + setback_m, hi + setback_m
        for side in (-1.0, 1.0):
            s = rng.uniform(0, spacing)
            while s < s_max:
                s += rng.exponential(spacing / dens)
                j = min(int(np.searchsorted(road.s, s)), len(road.s) - 1)
                _place(b, kind, road, rng, j, side, edge, lo, hi, occupied, n_variants)
    return b.build()


def _free(road: Road, cx, cz, heading, half_len, half_wid, clearance, occupied) -> list | None:
    """1 m grid cells of a footprint if it is clear of the road and of other objects."""
    na = int(np.ceil(2 * half_len)) + 2
    nb = int(np.ceil(2 * half_wid)) + 2
    a, b = np.meshgrid(np.linspace(-half_len, half_len, na), np.linspace(-half_wid, half_wid, nb))
    f, r = np.asarray(heading), np.array([heading[1], -heading[0]])
    px = cx + a.ravel() * f[0] + b.ravel() * r[0]
    pz = cz + a.ravel() * f[1] + b.ravel() * r[1]
    lat, _ = road.locate(px, pz)
    if np.any(np.abs(lat) < clearance):
        return None
    cells = set(
        zip(np.floor(px).astype(int).tolist(), np.floor(pz).astype(int).tolist(), strict=True)
    )
    if not cells.isdisjoint(occupied):
        return None
    return list(cells)


def _place(b, kind, road, rng, j, side, edge, lo, hi, occupied, n_variants):
    """One object of ``kind`` beside road sample ``j`` on ``side`` (-1 left, +1 right), ``lo`` to
    ``hi`` metres off the shoulder's ``edge``, unless its footprint is not clear. The draws
    come in a fixed order: the variant, the size, then (when placed) the shape."""
    t = road.t[j]
    right = np.array([t[1], -t[0]])
    var = int(rng.integers(n_variants))
    if kind in _NEW_KINDS:
        return _place_new(b, kind, road, rng, j, side, edge, lo, hi, occupied, var)
    depth, length, height, lateral = _classic_size(kind, rng, edge, lo, hi)
    cx, cz = road.c[j] + side * lateral * right
    heading = t if kind != "tree" else np.array([1.0, 0.0])
    foot = _rect(cx, cz, heading, length / 2, depth / 2)
    # Parked cars may stand on the shoulder; everything else keeps off it.
    clearance = road.half_width + 0.15 if kind == "car" else edge + 0.2
    cells = _free(road, cx, cz, heading, length / 2, depth / 2, clearance, occupied)
    if cells is None:
        return
    occupied.update(cells)
    y0 = float(road.ground_height(np.array([cx]), np.array([cz]))[0])
    spot = _Spot(cx, cz, y0, t, heading, side, length, depth, foot, var)
    b.begin()
    if kind in ("building", "block"):
        tex = (FACADE, ROOF) if kind == "building" else (BRICK, ROOF)
        b.prism(foot, foot, y0, y0 - height, tex, var, (3.0, 3.0) if kind == "building" else (1, 1))
    elif kind == "tree":
        _tree(b, rng, spot)
    elif kind == "fence":
        h = rng.uniform(1.0, 2.2)
        b.prism(foot, foot, y0, y0 - h, (PLANK, PLANK), var, (1.0, 1.0))
    elif kind == "hedge":
        b.prism(foot, foot, y0, y0 - rng.uniform(0.8, 1.8), (LEAVES, LEAVES), var, (1.5, 1.5))
    elif kind == "car":
        _parked_car(b, rng, spot)
    elif kind == "pole":
        h = rng.uniform(4.0, 9.0)
        b.prism(foot, foot, y0, y0 - h, (METAL, METAL), var, (1.0, 1.0))
    else:
        _sign(b, rng, spot)
    b.end()


@dataclass(frozen=True)
class _Spot:
    """Where a classic object stands: centre (cx, cz) on the ground at height y0 (world, m),
    the road's unit x-z direction ``t`` there, the object's ``heading``, the road ``side``, its
    footprint (length along the heading, depth across, m; ``foot`` (4, 2) corners) and the
    texture variant."""

    cx: float
    cz: float
    y0: float
    t: np.ndarray
    heading: np.ndarray
    side: float
    length: float
    depth: float
    foot: np.ndarray
    var: int


def _classic_size(kind: str, rng, edge: float, lo: float, hi: float):
    """(depth, length, height or None, lateral offset of the centre from the road's centre
    line) of a classic object, metres; ``height`` is drawn here for buildings and blocks only."""
    height = None
    if kind in ("building", "block"):
        depth, length = rng.uniform(6, 18), rng.uniform(8, 28)
        height = rng.uniform(5, 24) if kind == "building" else rng.uniform(3, 9)
        lateral = edge + rng.uniform(lo, hi) + depth / 2
    elif kind == "tree":
        depth = length = rng.uniform(2.0, 6.0)
        lateral = edge + rng.uniform(lo, hi) + depth / 2
    elif kind == "fence":
        depth, length = 0.15, rng.uniform(6, 16)
        lateral = edge + rng.uniform(lo, hi)
    elif kind == "hedge":
        depth, length = rng.uniform(0.8, 1.5), rng.uniform(5, 14)
        lateral = edge + rng.uniform(lo, hi) + depth / 2
    elif kind == "car":
        depth, length = 1.8, rng.uniform(3.9, 4.8)
        lateral = edge + rng.uniform(lo, hi) + depth / 2
    else:  # pole, sign
        depth = length = 0.3 if kind == "sign" else rng.uniform(0.15, 0.35)
        lateral = edge + rng.uniform(lo, hi)
    return depth, length, height, lateral


def _tree(b, rng, s: _Spot) -> None:
    """A trunk under a crown of two frusta."""
    cx, cz, y0, var = s.cx, s.cz, s.y0, s.var
    trunk_h = rng.uniform(1.5, 3.5)
    crown_h = rng.uniform(3.0, 8.0)
    r = s.length / 2
    ph = rng.uniform(0, np.pi)
    mid = y0 - trunk_h - crown_h * rng.uniform(0.3, 0.5)
    # Two frusta sharing their widest ring: convex together, so culling alone sorts them.
    b.prism(
        _ring(cx, cz, 0.5 * r, 8, ph),
        _ring(cx, cz, r, 8, ph),
        y0 - trunk_h,
        mid,
        LEAVES,
        var,
        (2.0, 2.0),
        caps="bottom",
    )
    b.prism(
        _ring(cx, cz, r, 8, ph),
        _ring(cx, cz, 0.25 * r, 8, ph),
        mid,
        y0 - trunk_h - crown_h,
        LEAVES,
        var,
        (2.0, 2.0),
        caps="top",
    )
    tw = rng.uniform(0.12, 0.25)
    # The trunk ends at the crown's bottom and is drawn after it: in front of that cap.
    b.prism(
        _ring(cx, cz, tw, 4, ph),
        _ring(cx, cz, tw, 4, ph),
        y0,
        y0 - trunk_h,
        BARK,
        var,
        (0.5, 1.0),
        caps="none",
    )


def _parked_car(b, rng, s: _Spot) -> None:
    """A body box with a glass cabin on top."""
    body_top = s.y0 - rng.uniform(0.9, 1.1)
    b.prism(s.foot, s.foot, s.y0, body_top, (CAR_PAINT, CAR_PAINT), s.var, (10, 10))
    cabin = _rect(s.cx, s.cz, s.heading, s.length * rng.uniform(0.25, 0.32), s.depth * 0.42)
    b.prism(
        cabin,
        cabin,
        body_top,
        body_top - rng.uniform(0.4, 0.55),
        (GLASS, CAR_PAINT),
        s.var,
        (10, 10),
    )


def _sign(b, rng, s: _Spot) -> None:
    """A post with a panel facing oncoming traffic on this side."""
    t, y0 = s.t, s.y0
    h = rng.uniform(2.0, 3.0)
    post = _rect(s.cx, s.cz, t, 0.04, 0.04)
    b.prism(post, post, y0, y0 - h, (METAL, METAL), s.var, (1.0, 1.0))
    face = -t if s.side > 0 else t
    pc = np.array([s.cx, s.cz]) - face * 0.06
    panel = _rect(pc[0], pc[1], np.array([face[1], -face[0]]), 0.4, 0.03)
    b.prism(panel, panel, y0 - h + 0.9, y0 - h, (SIGN, METAL), s.var, (1.0, 1.0))


_NEW_KINDS = ("conifer", "rock", "container", "pylon")


def _place_new(b, kind, road, rng, j, side, edge, lo, hi, occupied, var):
    """The held-out kinds: conifers, boulders, shipping containers, lattice-less pylons."""
    t = road.t[j]
    right = np.array([t[1], -t[0]])
    if kind == "conifer":
        depth = length = rng.uniform(2.0, 4.5)
    elif kind == "rock":
        depth, length = rng.uniform(1.0, 4.0), rng.uniform(1.0, 5.0)
    elif kind == "container":
        depth, length = 2.44, rng.choice([6.06, 12.19])
    else:
        depth = length = 0.8
    lateral = edge + rng.uniform(lo, hi) + depth / 2
    cx, cz = road.c[j] + side * lateral * right
    heading = t if kind == "container" else np.array([1.0, 0.0])
    cells = _free(road, cx, cz, heading, length / 2, depth / 2, edge + 0.2, occupied)
    if cells is None:
        return
    occupied.update(cells)
    y0 = float(road.ground_height(np.array([cx]), np.array([cz]))[0])
    ph = rng.uniform(0, np.pi)
    b.begin()
    if kind == "conifer":
        trunk_h, crown_h, r = rng.uniform(0.6, 1.5), rng.uniform(5.0, 14.0), length / 2
        # Six sides, no caps: the camera (>= 1.2 m) never sees under a crown this low.
        b.prism(_ring(cx, cz, r, 6, ph), _ring(cx, cz, 0.08 * r, 6, ph), y0 - trunk_h,
                y0 - trunk_h - crown_h, NEEDLES, var, (1.5, 1.5), caps="none")  # fmt: skip
        tw = rng.uniform(0.1, 0.2)
        b.prism(_ring(cx, cz, tw, 4, ph), _ring(cx, cz, tw, 4, ph), y0, y0 - trunk_h, BARK, var,
                (0.5, 1.0), caps="none")  # fmt: skip
    elif kind == "rock":
        k = 6
        radii = rng.uniform(0.6, 1.0, k)
        a = ph + np.arange(k) * 2 * np.pi / k
        ring = np.stack([np.cos(a), np.sin(a)], 1) * radii[:, None] * [length / 2, depth / 2]
        base = ring + [cx, cz]
        top = 0.55 * ring + [cx, cz] + rng.uniform(-0.2, 0.2, 2)
        b.prism(base, top, y0 + 0.2, y0 - rng.uniform(0.6, 2.5), ROCK, var, (1.5, 1.5))
    elif kind == "container":
        foot = _rect(cx, cz, heading, length / 2, depth / 2)
        b.prism(foot, foot, y0, y0 - 2.59, (CORRUGATED, CORRUGATED), var, (1.2, 2.6))
    else:  # pylon: a tapered mast with a cross arm
        h = rng.uniform(12.0, 22.0)
        b.prism(_ring(cx, cz, 0.4, 4, ph), _ring(cx, cz, 0.15, 4, ph), y0, y0 - h,
                METAL, var, (1.0, 2.0), caps="top")  # fmt: skip
        arm = _rect(cx, cz, t, 0.1, 3.0)
        b.prism(arm, arm, y0 - h + 1.5, y0 - h + 1.2, (METAL, METAL), var, (1.0, 1.0))
    b.end()


def merge(a: Scenery, b: Scenery) -> Scenery:
    """One scenery holding the objects of ``a`` and then those of ``b``."""
    if len(b.radius) == 0:
        return a
    if len(a.radius) == 0:
        return b

    def light(sc):
        return sc.light if sc.light is not None else np.full(len(sc.texture), np.nan)

    return Scenery(
        np.concatenate([a.corners, b.corners]),
        np.concatenate([a.normals, b.normals]),
        np.concatenate([a.texture, b.texture]),
        np.concatenate([a.variant, b.variant]),
        np.concatenate([a.repeat, b.repeat]),
        np.concatenate([a.centre, b.centre]),
        np.concatenate([a.radius, b.radius]),
        np.r_[a.start[:-1], b.start + a.start[-1]],
        None if a.light is None and b.light is None else np.r_[light(a), light(b)],
    )


def subset(sc: Scenery, objects: np.ndarray) -> Scenery:
    """The scenery of ``objects`` (indices, in order) only."""
    counts = sc.start[objects + 1] - sc.start[objects]
    faces = np.repeat(sc.start[objects] - np.cumsum(np.r_[0, counts[:-1]]), counts)
    faces = faces + np.arange(counts.sum())
    return Scenery(
        sc.corners[faces], sc.normals[faces], sc.texture[faces], sc.variant[faces],
        sc.repeat[faces], sc.centre[objects], sc.radius[objects], np.r_[0, np.cumsum(counts)],
        None if sc.light is None else sc.light[faces],
    )  # fmt: skip
