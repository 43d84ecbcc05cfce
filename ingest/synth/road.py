"""The road: a centreline that follows the camera path, and fast lookups on the ground.

World frame = KITTI camera frame of the first pose (x right, y down, z forward, metres). The car
drives in the right-hand lane of a two-lane road, so the road centreline is the camera path
shifted half a lane to the left; the ground lies ``camera_height`` (default ``CAMERA_HEIGHT``,
KITTI's 1.65 m) below the camera path, or follows a :class:`~.terrain.Terrain` (hills).

:meth:`Road.locate` answers, for world points (x, z): ``lat`` the signed lateral offset from the
centreline (metres, + to the right of the driving direction) and ``s`` the arc length of the
nearest centreline point (metres, for dashed lines). A coarse grid of the nearest centreline
sample (``cv2.distanceTransformWithLabels``) makes it O(1) per point; sliding along the tangent
then makes ``lat`` exact to millimetres.

Heights: a smooth field y = height(x, z) built from the driven path (the straight extensions are
left out: they may cross the map at another level). Where a KITTI loop revisits a street, the
two passes disagree in height by up to metres (GPS), so no single field keeps the camera 1.65 m
above the road on both; :meth:`Road.height_offset` gives the per-frame vertical shift of the
whole world that does. The field is blurred over ``HEIGHT_BLUR_M`` so that shift changes by
millimetres per frame almost everywhere (a few centimetres where such passes meet).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ingest.synth.terrain import Terrain

CAMERA_HEIGHT = 1.65  # m, KITTI camera above the road
SAMPLE_M = 0.25  # m between centreline samples
EXTEND_M = 500.0  # m of straight road added before the first and after the last pose
GRID_MARGIN_M = 90.0  # m of lookup grid around the centreline (objects stand within it)
MAX_GRID_CELLS = 12_000_000  # bounds memory for very long paths (cells grow beyond 1 m)
FAR = 1.0e4  # lat returned outside the grid: "far from any road"
HEIGHT_BLUR_M = 30.0  # m: spreads height disagreements between passes of a loop


def _forward_xz(pose: np.ndarray) -> np.ndarray:
    """Unit heading of a camera in the x-z plane (its optical axis, flattened)."""
    f = np.array([pose[0, 2], pose[2, 2]])
    n = np.linalg.norm(f)
    return f / n if n > 1e-6 else np.array([0.0, 1.0])


def _smooth(values: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing along the path, edge-padded so the ends stay put."""
    r = int(3 * sigma) + 1
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    pad = np.pad(values, ((r, r), (0, 0)), mode="edge")
    return np.stack([np.convolve(pad[:, i], k, mode="valid") for i in range(values.shape[1])], 1)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-9)


@dataclass
class Road:
    """Road centreline samples plus the lookup grid; see the module docstring for frames."""

    c: np.ndarray  # (n, 2) centreline samples (x, z), m
    t: np.ndarray  # (n, 2) unit tangents (x, z)
    s: np.ndarray  # (n,) arc length, m
    path: np.ndarray  # (n, 3) camera path (x, y, z) matching the samples
    ground: np.ndarray  # (n,) ground y under each sample, m
    lane_width: float  # m
    shoulder: float  # m of gravel beyond the asphalt
    origin: np.ndarray  # (2,) world (x, z) of grid cell (0, 0)'s corner
    cell: float  # m per grid cell
    nearest: np.ndarray  # (rows, cols) int32 index of the nearest sample (rows = z, cols = x)
    height: np.ndarray  # (rows, cols) float32 smooth ground y, cells as ``nearest``
    camera_height: float = CAMERA_HEIGHT  # m: the camera's optical centre above the road

    @property
    def half_width(self) -> float:
        """Asphalt half width (two lanes), m."""
        return self.lane_width

    @classmethod
    def from_poses(
        cls,
        poses: np.ndarray,
        rng: np.random.Generator,
        camera_height: float = CAMERA_HEIGHT,
        terrain: Terrain | None = None,
    ) -> Road:
        """Lay a road under the camera path of ``poses`` ((N, 4, 4) camera-to-world), the
        camera ``camera_height`` m above it. With ``terrain`` (a generated drive over hills) the
        ground is that height field everywhere; without, it is derived from the path."""
        lane = float(rng.uniform(3.0, 3.7))
        shoulder = float(rng.uniform(0.3, 1.2))
        p = poses[:, :3, 3]
        keep = np.r_[True, np.linalg.norm(np.diff(p[:, [0, 2]], axis=0), axis=1) > 0.05]
        p = p[keep]
        # Straight road before the start and after the end: the camera sees ~100 m ahead, and a
        # parked car has no path at all.
        h0, h1 = _forward_xz(poses[0]), _forward_xz(poses[-1])
        xz = np.vstack([p[0, [0, 2]] - EXTEND_M * h0, p[:, [0, 2]], p[-1, [0, 2]] + EXTEND_M * h1])
        y = np.r_[p[0, 1], p[:, 1], p[-1, 1]]
        arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(xz, axis=0), axis=1))]
        s = np.arange(0.0, arc[-1], SAMPLE_M)
        path = np.stack([np.interp(s, arc, xz[:, 0]), np.interp(s, arc, xz[:, 1])], axis=1)
        path = _smooth(path, 2.0)  # ~0.5 m: irons out pose jitter, keeps every bend
        ys = np.interp(s, arc, y)
        tang = _unit(np.gradient(path, axis=0))
        c = path + 0.5 * lane * np.stack([-tang[:, 1], tang[:, 0]], axis=1)  # half a lane left
        cs = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))]
        origin, cell, nearest = _nearest_grid(c)
        driven = np.flatnonzero((s >= EXTEND_M) & (s <= arc[-1] - EXTEND_M))
        if driven.size == 0:  # a parked car: one sample under it
            driven = np.array([np.argmin(np.abs(s - EXTEND_M))])
        _, _, near_driven = _nearest_grid(path[driven], (origin, cell, nearest.shape))
        ground = ys + camera_height
        if terrain is None:
            height = ground[driven][near_driven].astype(np.float32)
            height = cv2.GaussianBlur(height, (0, 0), max(HEIGHT_BLUR_M / cell, 1.0))
        else:  # the terrain itself, at cell centres (ground_height samples them there)
            rows, cols = nearest.shape
            gx = origin[0] + (np.arange(cols) + 0.5) * cell
            gz = origin[1] + (np.arange(rows) + 0.5) * cell
            height = terrain.height(gx[None, :], gz[:, None]).astype(np.float32)
            ground = terrain.height(path[:, 0], path[:, 1])
        path3 = np.stack([path[:, 0], ys, path[:, 1]], axis=1)
        ct = _unit(np.gradient(c, axis=0))
        return cls(
            c, ct, cs, path3, ground, lane, shoulder, origin, cell, nearest, height, camera_height
        )

    def locate(self, x: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(lat, s) of world points: signed offset from the centreline (+ right) and arc length.

        Points outside the grid get ``lat = FAR``.
        """
        x = np.asarray(x, np.float64)
        z = np.asarray(z, np.float64)
        u = (x - self.origin[0]) / self.cell
        v = (z - self.origin[1]) / self.cell
        rows, cols = self.nearest.shape
        inside = (u >= 0) & (u < cols) & (v >= 0) & (v < rows)
        j = np.zeros(x.shape, np.int64)
        j[inside] = self.nearest[v[inside].astype(np.int64), u[inside].astype(np.int64)]
        n = len(self.s)
        for _ in range(2):  # the grid is coarse: slide to the sample nearest the point itself
            a = (x - self.c[j, 0]) * self.t[j, 0] + (z - self.c[j, 1]) * self.t[j, 1]
            j = np.clip(j + np.rint(a / SAMPLE_M).astype(np.int64), 0, n - 1)
        dx, dz = x - self.c[j, 0], z - self.c[j, 1]
        a = dx * self.t[j, 0] + dz * self.t[j, 1]
        lat = dx * self.t[j, 1] - dz * self.t[j, 0]
        return np.where(inside, lat, FAR), self.s[j] + a

    def ground_height(self, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Smooth world ground y (down, m) at world (x, z); float32, same shape as ``x``."""
        x = np.asarray(x, np.float64)
        u = ((x - self.origin[0]) / self.cell - 0.5).reshape(-1)
        v = ((np.asarray(z, np.float64) - self.origin[1]) / self.cell - 0.5).reshape(-1)
        return sample(self.height, u, v, cv2.BORDER_REPLICATE).reshape(x.shape)

    def height_offset(self, position: np.ndarray) -> float:
        """Vertical shift (m, + down) of the world for a camera at ``position`` (x, y, z).

        Shifting ground and objects by it puts the road exactly ``camera_height`` below the
        camera.
        """
        p = np.asarray(position, np.float64)
        return float(p[1] + self.camera_height - self.ground_height(p[[0]], p[[2]])[0])


def _nearest_grid(c: np.ndarray, layout=None) -> tuple[np.ndarray, float, np.ndarray]:
    """Grid over the points' bounding box: index of the nearest point in every cell.

    ``layout = (origin, cell, shape)`` reuses an earlier grid's cells instead.
    """
    if layout is None:
        origin = c.min(axis=0) - GRID_MARGIN_M
        hi = c.max(axis=0) + GRID_MARGIN_M
        cell = max(1.0, float(np.sqrt(np.prod(hi - origin) / MAX_GRID_CELLS)))
        cols, rows = (np.ceil((hi - origin) / cell).astype(int) + 1).tolist()
    else:
        origin, cell, (rows, cols) = layout
    ij = np.clip(np.floor((c - origin) / cell).astype(np.int64), 0, [cols - 1, rows - 1])
    seeds = np.ones((rows, cols), np.uint8)
    seeds[ij[:, 1], ij[:, 0]] = 0
    which = np.zeros((rows, cols), np.int32)
    which[ij[:, 1], ij[:, 0]] = np.arange(len(c), dtype=np.int32)  # last sample per cell wins
    _, labels = cv2.distanceTransformWithLabels(
        seeds, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
    )
    label_to_sample = np.zeros(labels.max() + 1, np.int32)
    label_to_sample[labels[ij[:, 1], ij[:, 0]]] = which[ij[:, 1], ij[:, 0]]
    return origin, cell, label_to_sample[labels]


def sample(tex: np.ndarray, u: np.ndarray, v: np.ndarray, border=cv2.BORDER_WRAP) -> np.ndarray:
    """Bilinear lookup of a texture at float texel coordinates u (column), v (row), 1-D arrays.

    ``cv2.remap`` caps each side of its output at 32767, so long point lists are folded into rows.
    """
    n = u.size
    if n == 0:
        return np.zeros((0,) + tex.shape[2:], tex.dtype)
    width = min(n, 4096)
    rows = -(-n // width)
    mu = np.zeros(rows * width, np.float32)  # zero padding (np.pad costs more than the lookup)
    mv = np.zeros(rows * width, np.float32)
    mu[:n], mv[:n] = u.reshape(-1), v.reshape(-1)
    mu, mv = mu.reshape(rows, width), mv.reshape(rows, width)
    out = cv2.remap(tex, mu, mv, cv2.INTER_LINEAR, borderMode=border)
    return out.reshape((rows * width,) + tex.shape[2:])[:n]
