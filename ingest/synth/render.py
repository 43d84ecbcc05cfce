"""Pinhole camera and renderer for a :class:`~ingest.synth.world.World`.

Frames: poses are camera-to-world (KITTI: x right, y down, z forward, metres); images are
(H, W, 3) uint8 RGB, pixel (u, v) = (column, row), the centre of column u at coordinate u.

Per frame: every pixel's ray is cast onto the ground height field (marched, then interpolated) and
shaded procedurally from its world (x, z): road, markings, shoulder, grass and dirt, with noise
octaves faded out as the pixel footprint outgrows them (no shimmer) and haze with distance.
Rays that miss the ground within ``GROUND_MAX_M`` see the sky: a gradient, clouds and two
skyline layers at infinity (they move with rotation only). The scenery is painted over it, far
to near (:mod:`.raster`). A light blur and optional per-frame sensor noise finish the frame.
"""

from __future__ import annotations

import cv2
import numpy as np

from core.camera import kitti_intrinsics
from ingest.errors import IngestError
from ingest.synth.raster import VIEW_M, draw_scenery
from ingest.synth.road import sample
from ingest.synth.scenery import merge, subset
from ingest.synth.sensor import Sensor, motion_blur, vignette_map
from ingest.synth.textures import NOISE_PERIOD, NOISE_SIZE
from ingest.synth.world import OCTAVES_M, World

MIN_SIZE = 16  # pixels, each side
GROUND_MAX_M = 700.0  # farther ground is pure haze
NEAR_M = 40.0  # m: nearer ground is found by fixed-point steps (see Renderer._cast)
MARCH_STEPS = 16  # ray-march steps from NEAR_M / 2 to GROUND_MAX_M (28 % apart)


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _cover(inside: np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """Pixel coverage of a region from the signed distance (m, + inside) to its edge."""
    return np.clip(0.5 + inside / footprint, 0.0, 1.0)


class Renderer:
    """Renders a :class:`World` from camera poses at a fixed resolution."""

    def __init__(
        self,
        world: World,
        width: int,
        height: int,
        intrinsics: tuple[float, float, float, float] | None = None,
        sensor: Sensor | None = None,
    ):
        """``intrinsics``: (fx, fy, cx, cy) in pixels at ``width`` x ``height``; None is the KITTI
        camera resized to that size (:func:`core.camera.kitti_intrinsics`). ``sensor``: noise, vignetting,
        motion blur, white balance (None: the original world's camera)."""
        if int(width) < MIN_SIZE or int(height) < MIN_SIZE:
            raise IngestError(
                f"Renderer: image size {width}x{height} is too small (at least "
                f"{MIN_SIZE}x{MIN_SIZE} pixels)"
            )
        self.world = world
        self.width, self.height = int(width), int(height)
        if intrinsics is None:
            intrinsics = kitti_intrinsics(self.width, self.height)
        self.intrinsics = tuple(float(v) for v in intrinsics)
        fx, fy, cx, cy = self.intrinsics
        self.K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        self.projection = np.hstack([self.K, np.zeros((3, 1))])  # K @ [I | 0], as calib.txt
        u, v = np.meshgrid(np.arange(self.width), np.arange(self.height))
        self._rays = np.stack(
            [(u.ravel() - cx) / fx, (v.ravel() - cy) / fy, np.ones(u.size)], axis=0
        ).astype(np.float32)  # camera frame, z = 1
        self._ray_norm = np.linalg.norm(self._rays, axis=0)
        self._pixel_angle = 1.0 / np.sqrt(fx * fy)  # radians per pixel
        self.sensor = sensor or Sensor()
        self._vignette = vignette_map(self.width, self.height, cx, cy, self.sensor.vignette)
        wb = self.sensor.white_balance
        self._wb = None if wb is None else np.asarray(wb, np.float32)
        # Skyline heights (rad) tabulated over azimuth: a sum of ~60 sines per pixel is slow.
        az = np.linspace(-np.pi, np.pi, 8193)
        self._hill_az = az
        self._hill_top = [
            np.sum(layer[:, 1:2] * np.sin(layer[:, 0:1] * az[None] + layer[:, 2:3]), axis=0)
            for layer in world.hills
        ]
        lib = world.library
        # Per [texture, variant]: mean colour (faces of a few pixels) and level-0 tile size.
        self._means = np.array([[chain[-1].reshape(-1, 3).mean(0) for chain in t] for t in lib])
        self._tiles = np.array(
            [[(len(chain[0][0]), len(chain[0])) for chain in t] for t in lib], np.float64
        )

    def render(
        self,
        pose: np.ndarray,
        frame_index: int | None = None,
        *,
        time_s: float | None = None,
        gain: float = 1.0,
        motion: np.ndarray | None = None,
    ) -> np.ndarray:
        """The view from camera-to-world ``pose`` (4x4) as (H, W, 3) uint8 RGB.

        With ``frame_index``, adds sensor noise drawn from (world seed, frame_index), so frames
        stay reproducible; without, the image is a pure function of the pose. ``time_s`` places
        the moving traffic (default ``frame_index / rate``, else 0); ``gain`` is the exposure;
        ``motion`` (inv(pose) @ next pose, 4x4) blurs the frame over the sensor's shutter time.
        """
        pose = np.asarray(pose, dtype=np.float64)
        R = pose[:3, :3]
        road, pal = self.world.road, self.world.palette
        cam = pose[:3, 3].copy()
        # Lift the camera so the road under it is exactly 1.65 m below (see road.height_offset).
        cam[1] -= road.height_offset(cam)
        D = R.astype(np.float32) @ self._rays  # world-frame ray directions, camera z = 1
        n = D.shape[1]
        t_per = self._ray_norm  # metres of ray per unit of the z = 1 parameter
        img = np.empty((n, 3), np.float32)

        lam = self._cast(cam, D)
        dist = lam * t_per
        ground = dist < GROUND_MAX_M
        g, sky = np.flatnonzero(ground), np.flatnonzero(~ground)
        img[g] = self._shade_ground(cam, D[:, g], dist[g], lam[g])
        img[sky] = self._shade_sky(D[:, sky] / t_per[sky])
        img = img.reshape(self.height, self.width, 3)

        sun = pal.sun

        def shade(normals):
            return (0.62 + 0.5 * np.clip(normals @ sun, 0.0, None)).astype(np.float32)

        scenery = self.world.scenery
        traffic = self.world.traffic
        if traffic is not None and len(traffic):
            if time_s is None:
                time_s = 0.0 if frame_index is None else frame_index / self.sensor.rate_hz
            # Only the objects in view range join this frame's vehicles: copying every face of
            # a long drive's scenery each frame would cost more than drawing.
            near = np.linalg.norm(scenery.centre - cam, axis=1) < VIEW_M + scenery.radius
            scenery = merge(subset(scenery, np.flatnonzero(near)),
                            traffic.scenery(time_s, road, cam))  # fmt: skip
        draw_scenery(
            img,
            scenery,
            self.world.library,
            self._means,
            self._tiles,
            R.T,
            cam,
            self.K,
            shade,
            self._fog,
            pal.sky_horizon.astype(np.float32),
        )
        img = cv2.GaussianBlur(img, (3, 3), 0.5) * self._vignette
        fraction = self.sensor.shutter_s * self.sensor.rate_hz
        if motion is not None and fraction > 0:
            img = motion_blur(img, self.K, np.asarray(motion, np.float64), fraction)
        if self._wb is not None:
            img *= self._wb
        if frame_index is not None:
            rng = np.random.default_rng([self.world.seed, int(frame_index), 0x6E6F6973])
            noise = np.float32(self.sensor.noise / 255.0)
            img += noise * rng.standard_normal(img.shape, dtype=np.float32)
        if gain != 1.0:
            img *= np.float32(gain)
        return np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)

    def _cast(self, cam: np.ndarray, D: np.ndarray) -> np.ndarray:
        """Per ray: the z = 1 parameter of its first hit on the ground height field (inf: none
        within ``GROUND_MAX_M``). ``cam``: camera position (world, m); ``D``: (3, N) world rays.

        Near ground: fixed-point steps (lam = height(hit) / Dy) from the ground under the
        camera, kept where they converge within ``NEAR_M``. They are not enough beyond: they
        diverge once the ground's grade nears the ray's slope (1.65 m / 30 m = 5.5 %), and drew
        far hills at the wrong distance, sliding against the true motion from frame to frame.
        The other rays (pointing up too: a hill ahead can rise above the camera) are marched
        out in geometric steps to the first point below the ground, then interpolated.
        """
        road = self.world.road
        t_per = self._ray_norm
        lam = np.full(D.shape[1], np.inf)

        def gap(idx, d):  # ground y - ray y at distance d (m) along rays idx: > 0 above ground
            k = d / t_per[idx]
            x, y, z = cam[0] + k * D[0, idx], cam[1] + k * D[1, idx], cam[2] + k * D[2, idx]
            return road.ground_height(x, z) - y

        f0 = float(road.ground_height(cam[[0]], cam[[2]])[0]) - cam[1]  # > 0: camera above
        down = np.flatnonzero(D[1] > 1e-6)
        k = f0 / D[1, down]
        for _ in range(3):
            hx, hz = cam[0] + k * D[0, down], cam[2] + k * D[2, down]
            k = np.maximum(road.ground_height(hx, hz) - cam[1], 0.05) / D[1, down]
        dist = k * t_per[down]
        near = (dist < NEAR_M) & (np.abs(gap(down, dist)) < 0.01)
        lam[down[near]] = k[near]

        top = float(road.height.min())  # the highest ground anywhere (y is down)
        far_y = cam[1] + GROUND_MAX_M / t_per * D[1]
        live = np.isinf(lam) & (np.maximum(far_y, cam[1]) > top)  # the others pass above it all
        live = np.flatnonzero(live)
        prev_d, prev_f = 0.0, np.full(live.size, f0)  # the last distance marched, the gaps there
        for d in np.geomspace(0.5 * NEAR_M, GROUND_MAX_M, MARCH_STEPS):
            if live.size == 0:
                break
            f = gap(live, d)
            hit = f <= 0
            if hit.any():
                a, b = np.full(int(hit.sum()), prev_d), np.full(int(hit.sum()), d)
                fa, fb = prev_f[hit], f[hit]
                idx = live[hit]
                for _ in range(5):  # regula falsi: the ground is smooth within a bracket
                    m = a + (b - a) * fa / np.maximum(fa - fb, 1e-9)
                    fm = gap(idx, m)
                    above = fm > 0
                    a, fa = np.where(above, m, a), np.where(above, fm, fa)
                    b, fb = np.where(above, b, m), np.where(above, fb, fm)
                lam[idx] = (a + (b - a) * fa / np.maximum(fa - fb, 1e-9)) / t_per[idx]
            # Rays climbing above the highest ground stay above it: drop them.
            keep = ~hit & ~((D[1, live] <= 0) & (cam[1] + d / t_per[live] * D[1, live] < top))
            live, prev_d, prev_f = live[keep], d, f[keep]
        return lam

    def _fog(self, dist: np.ndarray) -> np.ndarray:
        """Fraction of haze at a distance (m): 0 near, exactly 1 at GROUND_MAX_M."""
        f = self.world.palette.fog_m
        return np.clip((1 - np.exp(-dist / f)) / (1 - np.exp(-GROUND_MAX_M / f)), 0, 1)

    def _octave(self, k: int, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Noise octave k at world (x, z): rotated and offset per octave so they don't align."""
        lam = OCTAVES_M[k]
        a = 0.7 * k + 0.3
        c, s = np.cos(a), np.sin(a)
        u = np.mod((c * x - s * z) * (NOISE_PERIOD / lam) + 37.0 * k, NOISE_SIZE)
        v = np.mod((s * x + c * z) * (NOISE_PERIOD / lam) + 91.0 * k, NOISE_SIZE)
        return sample(self.world.octaves[k], u, v)

    def _shade_ground(self, cam, D, dist, lam) -> np.ndarray:
        world = self.world
        road, pal = world.road, world.palette
        x = cam[0] + lam * D[0]
        z = cam[2] + lam * D[2]
        # Footprint of a pixel on the ground (m): across the ray, and stretched along it.
        fp_t = np.maximum(dist * self._pixel_angle, 1e-3)
        cos_i = np.clip(D[1] / np.linalg.norm(D, axis=0), 0.02, 1.0)
        fp_r = fp_t / cos_i
        fp = np.sqrt(fp_t * fp_r)
        noise = []
        for k, lam_k in enumerate(OCTAVES_M):
            w = np.clip(2.0 - 4.0 * fp / lam_k, 0.0, 1.0)  # fade before the octave aliases
            live = w > 0
            n = np.zeros_like(x, dtype=np.float32)
            n[live] = self._octave(k, x[live], z[live]) * w[live]
            noise.append(n)
        n0, n1, n2, n3, n4 = noise

        lat, s = road.locate(x, z)
        alat = np.abs(lat)
        half = road.half_width
        mix = _smoothstep(0.5 + pal.soil_bias + 0.45 * n0 + 0.25 * n1)[:, None]
        soil = pal.grass * (1 - mix) + pal.dirt * mix
        lum = 1.0 + 0.1 * n1 + 0.14 * n2 + 0.13 * n3 + 0.1 * n4
        col = soil * lum[:, None]
        near_road = alat < half + road.shoulder + 2.0
        if np.any(near_road):
            i = np.flatnonzero(near_road)
            col[i] = self._shade_road(i, lat, alat, s, fp_t, fp_r, noise, col)
        if world.look is not None:
            col = col * self._ground_light(x, z, lat, s)[:, None]
        col = col.astype(np.float32)
        fog = self._fog(dist)[:, None]
        return col + fog * (pal.sky_horizon - col)

    def _ground_light(self, x, z, lat, s) -> np.ndarray:
        """Light on the ground at world (x, z): cloud and object shadows, tunnel lamps."""
        world = self.world
        light = np.ones(len(x), np.float32)
        if world.shadows is not None:  # objects' and clouds' shadows, baked into one map
            light -= world.shadows.at(x, z)
        if world.tunnel is not None:
            inside = world.tunnel.inside(s, lat)
            light[inside] = world.tunnel.ground_light(s[inside])
        return light

    def _shade_road(self, i, lat, alat, s, fp_t, fp_r, noise, col):
        road, pal = self.world.road, self.world.palette
        half, lane = road.half_width, road.lane_width
        n0, n1, n2, n3, n4 = (n[i] for n in noise)
        lat, alat, s, fp_t, fp_r = lat[i], alat[i], s[i], fp_t[i], fp_r[i]
        col = col[i]
        # Gravel shoulder with a ragged grass edge.
        shoulder = _cover(half + road.shoulder + 0.25 * n2 + 0.1 * n3 - alat, fp_t)[:, None]
        grit = 1.0 + 0.08 * n2 + 0.15 * n3 + 0.2 * n4
        col = col + shoulder * (pal.gravel * grit[:, None] - col)
        # Asphalt: repair patches, fine grain, darker wheel tracks in both lanes.
        tone = 1.0 + 0.05 * n1 + 0.05 * n2 + 0.06 * n3 + 0.08 * n4
        tone = tone - 0.1 * _smoothstep(n0 - 1.1) + 0.05 * _smoothstep(-n0 - 1.2)
        track = np.abs(np.abs(alat - 0.5 * lane) - 0.8)
        tone = tone - 0.06 * np.clip(1.0 - track / 0.45, 0.0, 1.0)
        if pal.joints_m > 0:  # concrete slabs: a dark joint across the road every few metres
            ph = np.abs(np.mod(s, pal.joints_m) - 0.5 * pal.joints_m)
            tone = tone - 0.25 * _cover(0.02 - (0.5 * pal.joints_m - ph), fp_r)
        asphalt = _cover(half - alat, fp_t)[:, None]
        col = col + asphalt * (pal.asphalt * tone[:, None] - col)
        # Markings: solid edge lines and a dashed centre line (3 m on, 6 m off), worn; or a
        # double solid centre line.
        edge = _cover(0.075 - np.abs(alat - (half - 0.3)), fp_t)
        if not pal.edge_lines:
            edge = np.zeros_like(edge)
        if pal.centre_line == "double":
            centre = _cover(0.05 - np.abs(alat - 0.1), fp_t)
        else:
            ph = np.mod(s, 9.0)
            dash = _cover(np.maximum(np.minimum(ph, 3.0 - ph), ph - 9.0), fp_r)
            centre = _cover(0.06 - alat, fp_t) * dash
        paint = (np.maximum(edge, centre) * np.clip(0.85 + 0.15 * n3 - 0.1 * n2, 0, 1))[:, None]
        return col + paint * (pal.marking - col)

    def _shade_sky(self, d: np.ndarray) -> np.ndarray:
        """Sky colour of unit world directions d (3, n): gradient, clouds, skyline layers."""
        world, pal = self.world, self.world.palette
        el = np.arcsin(np.clip(-d[1], -1.0, 1.0))  # elevation, rad (y is down)
        az = np.arctan2(d[0], d[2])
        g = np.clip(el / 0.7, 0.0, 1.0) ** 0.6
        col = pal.sky_horizon * (1 - g[:, None]) + pal.sky_zenith * g[:, None]
        up = np.flatnonzero(el > 0.01)
        if up.size:
            # Clouds on a plane far above: direction-only, so they move with rotation alone.
            q = d[:, up] / np.maximum(-d[1, up], 1e-3)
            cov = sample(world.clouds, np.mod(q[0] * 30.0, 256), np.mod(q[2] * 30.0, 256))
            fade = np.clip((el[up] - 0.01) / 0.12, 0.0, 1.0)
            cloud = (_smoothstep(0.6 * (cov - 0.2)) * 0.85 * fade)[:, None]
            col[up] += cloud * (np.array([0.96, 0.96, 0.97]) - col[up])
        for table, colour in zip(self._hill_top, (pal.hills_far, pal.hills_near), strict=True):
            top = np.interp(az, self._hill_az, table)
            cov = _cover(top - el, np.full_like(el, self._pixel_angle))
            base = np.clip(1.0 - el / np.maximum(top, 1e-3), 0.0, 1.0)  # hazier at the foot
            tint = colour + 0.35 * base[:, None] * (pal.sky_horizon - colour)
            col += cov[:, None] * (tint - col)
        return col.astype(np.float32)
