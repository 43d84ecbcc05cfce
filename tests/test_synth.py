"""Tests of ingest.synth: car-like motion, the KITTI layout on disk, determinism, real images."""

from __future__ import annotations

import json

import numpy as np
import pytest
from factories import SHARED_DATA, shared

from core.trajectory_io import read_kitti_poses
from ingest.errors import IngestError
from ingest.kitti import open_sequence, read_image
from ingest.synth import (
    Renderer,
    World,
    generate_motion,
    generate_sequence,
    kitti_intrinsics,
    load_pose_file,
)
from ingest.synth.generate import _setup
from ingest.synth.randomise import HELDOUT, TRAIN, draw_look
from ingest.synth.road import CAMERA_HEIGHT

KITTI_04 = SHARED_DATA / "kitti_poses" / "04.txt"


def _needs_kitti() -> None:
    shared("kitti_poses/04.txt")


@pytest.fixture(scope="module")
def moving():
    """A short generated drive, its world and a small renderer (built once: ~1 s)."""
    poses = generate_motion(40, seed=3)
    world = World.build(poses, seed=3)
    return poses, world, Renderer(world, 128, 64)


# --------------------------------------------------------------------------------------------------
# Motion


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_generated_motion_is_car_like(seed):
    poses = generate_motion(1500, seed=seed)
    assert poses.shape == (1500, 4, 4) and poses.dtype == np.float64
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-12)
    R = poses[:, :3, :3]
    np.testing.assert_allclose(
        R.transpose(0, 2, 1) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-9
    )
    assert np.allclose(poses[:, 1, 3], 0.0)  # drives in the x-z plane (y is down)
    step = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    speed = step * 10.0
    assert speed.max() <= 15.0 + 1e-6 and speed.mean() > 2.0
    accel = np.diff(speed) * 10.0
    assert np.abs(accel).max() < 4.0  # m/s^2: no teleporting, no instant stops
    yaw = np.unwrap(np.arctan2(poses[:, 0, 2], poses[:, 2, 2]))
    assert np.abs(np.diff(yaw) * 10.0).max() < 0.5  # rad/s
    assert np.ptp(yaw) > 0.2  # it does turn
    rel = np.linalg.inv(poses[:-1]) @ poses[1:]  # motion in the previous camera frame
    moving = step > 0.05
    assert np.all(rel[moving, 2, 3] > 0.9 * step[moving])  # mostly forward (+z)
    tilt = np.degrees(np.arccos(np.clip(poses[:, 1, 1], -1, 1)))
    assert tilt.max() < 2.0  # pitch and roll stay small


def test_generated_motion_is_deterministic():
    a, b, c = generate_motion(50, 7), generate_motion(50, 7), generate_motion(50, 8)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)


def test_motion_rejects_bad_arguments():
    with pytest.raises(IngestError, match="num_frames must be >= 1, got 0"):
        generate_motion(0, seed=0)
    with pytest.raises(IngestError, match="rate_hz must be positive, got 0.0"):
        generate_motion(10, seed=0, rate_hz=0.0)


def test_pose_file_is_rebased_and_subsampled():
    _needs_kitti()
    raw = read_kitti_poses(KITTI_04)
    got = load_pose_file(KITTI_04, num_frames=5, start=10, stride=3)
    want = np.linalg.inv(raw[10])[None] @ raw[10:25:3]
    np.testing.assert_allclose(got, want, atol=1e-12)
    np.testing.assert_allclose(got[0], np.eye(4), atol=1e-12)
    with pytest.raises(
        IngestError, match=r"04.txt: holds 271 poses; 271 frames from 1 .* need 272"
    ):
        load_pose_file(KITTI_04, num_frames=len(raw), start=1)


# --------------------------------------------------------------------------------------------------
# World and renderer


def test_road_follows_the_path(moving):
    poses, world, _ = moving
    road = world.road
    lat, _ = road.locate(poses[:, 0, 3], poses[:, 2, 3])
    np.testing.assert_allclose(lat, road.lane_width / 2, atol=0.05)  # the right-hand lane
    for p in poses[::10, :3, 3]:
        ground = road.ground_height(p[[0]], p[[2]])[0] + road.height_offset(p)
        assert ground - p[1] == pytest.approx(CAMERA_HEIGHT, abs=1e-3)


def test_objects_stand_at_many_depths_off_the_road(moving):
    _, world, _ = moving
    sc, road = world.scenery, world.road
    assert len(sc.radius) > 50
    lat, _ = road.locate(sc.centre[:, 0], sc.centre[:, 2])
    off = np.abs(lat) - road.half_width
    assert np.all(off > 0)
    assert off.min() < 4.0 and off.max() > 35.0


def test_intrinsics_scale_kitti():
    fx, fy, cx, cy = kitti_intrinsics(1241, 376)
    assert (fx, fy, cx, cy) == pytest.approx((718.856, 718.856, 607.1928, 185.2157))
    fx, fy, cx, cy = kitti_intrinsics(640, 192)
    assert fx == pytest.approx(370.7, abs=0.1) and cy == pytest.approx(94.6, abs=0.1)
    # a definition at any size: the principal point at KITTI's fraction of the image
    assert cx / 640 == pytest.approx(607.1928 / 1241, abs=1e-15)


def test_frames_look_like_a_road_scene(moving):
    poses, _, renderer = moving
    img = renderer.render(poses[0]).astype(np.float64)
    assert img.shape == (64, 128, 3)
    sky, ground = img[:8], img[-16:]
    road = img[-12:, 48:80]  # the asphalt ahead of the car
    assert sky.mean() > road.mean() + 20  # bright sky, dark asphalt
    assert sky[..., 2].mean() > sky[..., 0].mean() + 10  # blue sky
    assert ground.std() > 8  # texture on the ground, not a flat fill
    # Not noise: neighbouring pixels agree far more than independent ones would.
    g = img.mean(axis=2)
    dx = np.abs(np.diff(g, axis=1)).mean()
    shuffled = np.random.default_rng(0).permutation(g.ravel()).reshape(g.shape)
    assert dx < 0.5 * np.abs(np.diff(shuffled, axis=1)).mean()


def test_frames_move_with_the_camera(moving):
    poses, _, renderer = moving
    k = int(np.argmax(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)))
    a, b = (renderer.render(poses[i]).astype(np.int16) for i in (k, k + 1))
    assert np.abs(a - b).mean() > 3.0  # a moving car sees a changing image
    still = renderer.render(poses[k])
    assert np.array_equal(still, renderer.render(poses[k]))  # no noise without a frame index
    n1, n2 = (renderer.render(poses[k], frame_index=i).astype(np.int16) for i in (1, 2))
    assert 0 < np.abs(n1 - n2).mean() < 2.0  # a parked car: only sensor noise changes


def test_renderer_handles_any_size_and_rejects_tiny(moving):
    poses, world, _ = moving
    for w, h in ((16, 16), (64, 32), (97, 41)):
        assert Renderer(world, w, h).render(poses[5]).shape == (h, w, 3)
    with pytest.raises(IngestError, match="image size 8x64 is too small"):
        Renderer(world, 8, 64)


# --------------------------------------------------------------------------------------------------
# Sequences on disk


def test_sequence_layout_and_determinism(tmp_path):
    kw = dict(num_frames=6, width=64, height=32, seed=5)
    seq_dir = generate_sequence(tmp_path / "a", "00", **kw)
    assert seq_dir == tmp_path / "a" / "sequences" / "00"
    seq = open_sequence(tmp_path / "a", "00")
    assert len(seq) == 6
    np.testing.assert_allclose(seq.times_s, np.arange(6) / 10.0)
    look = draw_look(5, "train")
    cams = _setup(6, 64, 32, 5, None, 0, 1).cams  # the poses the frames were rendered from
    np.testing.assert_allclose(seq.poses, np.linalg.inv(cams[0]) @ cams, atol=1e-9)
    np.testing.assert_allclose(seq.poses[0], np.eye(4), atol=1e-12)
    assert seq.intrinsics() == pytest.approx(look.intrinsics(64, 32))
    assert seq.meta["synth"]["look"] == look.to_json() and seq.meta["synth"]["world"] == "train"
    img = read_image(seq.image_paths[0])
    assert img.shape == (32, 64, 3) and img.dtype == np.uint8

    ticks = []
    generate_sequence(tmp_path / "b", "00", progress=ticks.append, **kw)
    assert ticks == [1, 2, 3, 4, 5, 6]
    for p in seq.image_paths:
        assert p.read_bytes() == (tmp_path / "b" / p.relative_to(tmp_path / "a")).read_bytes()
    generate_sequence(tmp_path / "c", "00", **{**kw, "seed": 6})
    other = tmp_path / "c" / "sequences" / "00" / "image_2" / "000000.png"
    assert other.read_bytes() != seq.image_paths[0].read_bytes()


def test_sequence_from_a_kitti_pose_file(tmp_path):
    _needs_kitti()

    class Bar:  # tqdm-like
        n = 0

        def update(self, k):
            self.n += k

    bar = Bar()
    generate_sequence(
        tmp_path,
        "04",
        num_frames=4,
        width=64,
        height=32,
        pose_file=KITTI_04,
        start=100,
        stride=2,
        progress=bar,
    )
    assert bar.n == 4
    seq = open_sequence(tmp_path, "04")
    raw = read_kitti_poses(KITTI_04)
    want = np.linalg.inv(raw[100])[None] @ raw[100:108:2]
    np.testing.assert_allclose(seq.poses, want, atol=1e-8)
    assert len(seq.image_paths) == 4


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(num_frames=1), "num_frames must be at least 2, got 1"),
        (dict(num_frames=5, width=8), "too small"),
        (dict(num_frames=5, height=15), "too small"),
        (dict(), "give num_frames or a pose_file"),
    ],
)
def test_sequence_rejects_bad_arguments(tmp_path, kwargs, match):
    with pytest.raises(IngestError, match=match):
        generate_sequence(tmp_path, "00", **kwargs)


def test_sequence_rejects_a_short_pose_file(tmp_path):
    _needs_kitti()
    n = len(read_kitti_poses(KITTI_04))
    with pytest.raises(IngestError, match=rf"04.txt: holds {n} poses; {n} frames from 5 .* need {n + 5}"):  # fmt: skip
        generate_sequence(tmp_path, "04", num_frames=n, start=5, pose_file=KITTI_04)
    with pytest.raises(IngestError, match=r"04.txt: start must be >= 0 and stride >= 1 \(got 0, 0\)"):  # fmt: skip
        generate_sequence(tmp_path, "04", num_frames=10, stride=0, pose_file=KITTI_04)


def test_mcap_log_matches_the_kitti_sequence(tmp_path):
    # The same seed gives the same world and path in either layout; the MCAP's frames are
    # JPEG (lossy), its poses and calibration exact.
    from ingest.cli import main as ingest_main
    from ingest.mcap.reader import read_frames, scan_camera_log
    from ingest.synth import generate_log

    seq = generate_sequence(tmp_path / "kitti", "07", num_frames=6, width=96, height=80, seed=3)
    log_path = generate_log(tmp_path / "logs", "07", num_frames=6, width=96, height=80, seed=3)
    assert log_path == tmp_path / "logs" / "07.mcap" and not list(log_path.parent.glob("*.tmp"))
    log = scan_camera_log(log_path)
    kitti = open_sequence(tmp_path / "kitti", "07")
    assert len(log) == 6 and log.pose_topic == "/camera/pose"
    np.testing.assert_allclose(log.poses, kitti.poses, atol=1e-9)
    np.testing.assert_allclose(log.intrinsics, kitti.intrinsics(), atol=1e-9)
    assert np.diff(log.log_times_ns).tolist() == [100_000_000] * 5
    for payload, path in zip(
        read_frames(log, 0, 5), sorted((seq / "image_2").glob("*.png")), strict=True
    ):
        diff = np.abs(payload.rgb.astype(int) - read_image(path).astype(int))
        assert diff.mean() < 4.0  # JPEG quality 90
    # the CLI renders both formats, several sequences in parallel
    argv = ["synth", "--out", str(tmp_path / "cli"), "--format", "mcap", "--sequences", "2"]
    assert ingest_main([*argv, "--frames", "3", "--size", "96x80", "--workers", "2", "-q"]) == 0
    assert sorted(p.name for p in (tmp_path / "cli").iterdir()) == ["00.mcap", "01.mcap"]


# --------------------------------------------------------------------------------------------------
# Rendering faster: the batched painter and frames shared out between workers


def test_batched_painter_paints_the_per_face_loops_pixels(moving, monkeypatch):
    import synth_reference

    from ingest.synth import raster

    poses, world, _ = moving
    r = Renderer(world, 320, 96)
    frames = list(enumerate(poses[::3]))
    new = [r.render(p, frame_index=i) for i, p in frames]
    monkeypatch.setattr(raster, "paint_faces", synth_reference.paint_faces)
    old = [r.render(p, frame_index=i) for i, p in frames]
    for a, b in zip(new, old, strict=True):
        np.testing.assert_array_equal(a, b)


def test_parts_share_frames_between_workers():
    from ingest.synth.generate import _parts

    assert sorted(_parts([160] * 24, 2)) == [(j, 0, 160) for j in range(24)]  # enough whole
    one = _parts([400], 2)
    assert [(a, b) for _, a, b in sorted(one)] == [(0, 200), (200, 400)]
    assert [(a, b) for _, a, b in sorted(_parts([400], 3))] == [(0, 133), (133, 267), (267, 400)]
    assert len(_parts([60], 2)) == 1  # no part shorter than MIN_CHUNK (50) frames
    mixed = _parts([300, 40, 100], 4)  # the longest is split first, the longest part first
    assert sorted(mixed) == [(0, 0, 150), (0, 150, 300), (1, 0, 40), (2, 0, 100)]
    assert mixed[0][2] - mixed[0][1] == 150


@pytest.mark.parametrize("world", ["train", "heldout"])
@pytest.mark.parametrize("fmt", ["kitti", "mcap"])
def test_generate_many_in_parts_writes_the_same_bytes(tmp_path, fmt, world):
    from ingest.synth import generate_log
    from ingest.synth.generate import SynthJob, generate_many

    jobs = [SynthJob("00", num_frames=30, width=64, height=32, seed=4, world=world),
            SynthJob("01", num_frames=12, width=64, height=32, seed=5, world=world)]  # fmt: skip
    ticks, done = [], []
    paths = generate_many(
        tmp_path / "many", jobs, fmt=fmt, workers=3, min_chunk=8, progress=ticks.append,
        done=done.append,
    )  # fmt: skip
    assert ticks[-1] == 42 and len(ticks) == 3  # frames, part by part: the 30 went in 2 parts
    assert sorted(done) == sorted(paths)
    write = generate_log if fmt == "mcap" else generate_sequence
    for job in jobs:
        write(tmp_path / "one", job.name, num_frames=job.num_frames, width=64, height=32,
              seed=job.seed, world=world)  # fmt: skip
    one = {p.relative_to(tmp_path / "one"): p.read_bytes() for p in (tmp_path / "one").rglob("*")
           if p.is_file()}  # fmt: skip
    many = {p.relative_to(tmp_path / "many"): p.read_bytes()
            for p in (tmp_path / "many").rglob("*") if p.is_file()}  # fmt: skip
    assert one.keys() == many.keys() and len(one) >= (2 if fmt == "mcap" else 46)
    assert all(one[k] == many[k] for k in one)


def test_generate_many_checks_every_job_before_rendering(tmp_path):
    from ingest.synth.generate import SynthJob, generate_many

    jobs = [SynthJob("00", num_frames=10, width=64, height=32), SynthJob("01", num_frames=1)]
    with pytest.raises(IngestError, match="at least 2"):
        generate_many(tmp_path, jobs, workers=2)
    assert not (tmp_path / "sequences").exists()  # nothing written


# --------------------------------------------------------------------------------------------------
# Domain randomisation: world families, knobs, ground truth under the randomised camera

KNOBS = ("camera_height_m", "focal_scale", "max_speed", "stop_probability", "stop_s",
         "min_radius_m", "max_grade", "traffic_per_km", "tunnel_m", "sun_elevation_deg",
         "exposure", "exposure_drift", "fog_m", "noise", "shutter_ms", "vignette",
         "jpeg_quality", "cloud_shadow", "object_shadow")  # fmt: skip


@pytest.fixture(scope="module")
def looks():
    return {f.name: [draw_look(s, f.name) for s in range(300)] for f in (TRAIN, HELDOUT)}


def test_families_are_disjoint_in_the_recorded_draws(looks):
    train, held = looks["train"], looks["heldout"]
    for key in ("ground", "road", "objects"):
        a, b = {getattr(k, key) for k in train}, {getattr(k, key) for k in held}
        assert a.isdisjoint(b), key
        assert a == set(getattr(TRAIN, {"objects": "object_sets"}.get(key, key + "s")))
    for key in ("camera_height_m", "focal_scale"):  # higher camera; wider lens
        a, b = ([getattr(k, key) for k in draws] for draws in (train, held))
        assert max(a) < min(b) or max(b) < min(a), key
    assert max(abs(k.pitch_deg) for k in train) < min(abs(k.pitch_deg) for k in held)
    assert {k.pitch_deg > 0 for k in held} == {True, False}  # up and down both drawn
    from ingest.synth.scenery import OBJECT_SETS

    train_kinds = {kind for s in TRAIN.object_sets for kind in OBJECT_SETS[s]}
    held_kinds = {kind for s in HELDOUT.object_sets for kind in OBJECT_SETS[s]}
    assert train_kinds.isdisjoint(held_kinds)


def test_every_knob_stays_in_its_range_and_spreads(looks):
    for name, draws in looks.items():
        fam = TRAIN if name == "train" else HELDOUT
        for key in KNOBS:
            lo, hi = getattr(fam, key)
            v = np.array([getattr(k, key) for k in draws], float)
            assert np.all((v >= lo - 0.5 * (key == "jpeg_quality")) & (v <= hi + 0.5)), key
            assert np.all(v <= hi + (0.5 if key == "jpeg_quality" else 0.0)), key
            assert np.ptp(v) > 0.6 * (hi - lo), key  # the range is used, not one value
        off = np.abs([k.principal_offset for k in draws])
        assert off.max() <= fam.principal_offset and off.max() > 0.8 * fam.principal_offset
        assert 0.2 < np.mean([k.tunnel for k in draws]) < 0.5
    assert len({k.jpeg_quality for k in looks["train"]}) > 20


def test_look_is_a_pure_function_of_seed_and_family():
    from ingest.synth.randomise import Look

    a = draw_look(7, "train")
    assert a == draw_look(7, "train") and a != draw_look(8, "train")
    assert draw_look(7, "heldout").world == "heldout"
    assert Look.from_json(a.to_json()) == a
    with pytest.raises(IngestError, match="unknown world family"):
        draw_look(0, "nowhere")


def test_a_pool_of_looks_shares_the_appearance_and_keeps_each_drive(tmp_path):
    from ingest.synth.randomise import APPEARANCE, Look

    pooled = [draw_look(s, "train", looks=4) for s in range(12)]
    for s, look in enumerate(pooled):
        own, base = draw_look(s, "train"), draw_look(s % 4, "train")
        assert look.look_seed == s % 4 and look.seed == s
        assert all(getattr(look, k) == getattr(base, k) for k in APPEARANCE)
        rest = [f for f in Look.__dataclass_fields__ if f not in APPEARANCE + ("look_seed",)]
        assert all(getattr(look, k) == getattr(own, k) for k in rest)  # drive, tunnel, seed
        assert Look.from_json(look.to_json()) == look
    assert len({(k.ground, k.road, k.objects, k.fog_m) for k in pooled}) == 4
    assert draw_look(5, "train", looks=None) == draw_look(5, "train")
    with pytest.raises(IngestError, match="looks must be >= 1"):
        draw_look(3, "train", looks=0)
    with pytest.raises(IngestError, match="needs a randomised world"):
        generate_sequence(tmp_path, "00", num_frames=4, width=32, height=16, world="classic",
                          looks=2)  # fmt: skip
    # The pool reaches the written frames: seeds 1 and 3 of a 2-look pool share a look.
    seq = [generate_sequence(tmp_path, f"{s:02d}", num_frames=2, width=48, height=16, seed=s,
                             looks=2) for s in (1, 3)]  # fmt: skip
    meta = [json.loads((p / "meta.json").read_text()) for p in seq]
    assert [m["synth"]["look"]["look_seed"] for m in meta] == [1, 1]
    assert meta[0]["synth"]["look"]["ground"] == meta[1]["synth"]["look"]["ground"]


def test_drives_reach_30_ms_stand_still_turn_sharply_and_climb():
    from ingest.synth.motion import DriveStyle, drive
    from ingest.synth.terrain import Terrain

    style = DriveStyle(max_speed=30.0, stop_probability=0.3, stop_s=4.0, min_radius_m=7.0)
    fastest, longest_stop, yaw_rate, grades = 0.0, 0, 0.0, []
    for seed in range(4):
        terrain = Terrain.draw(np.random.default_rng(seed), 0.08)
        cams = drive(900, seed, 10.0, style, terrain, 1.5)
        p = cams[:, :3, 3]
        speed = np.linalg.norm(np.diff(p, axis=0), axis=1) * 10.0
        assert speed.max() <= 30.0 * 1.005  # (arc length is horizontal: +0.3 % on 8 % grades)
        fastest = max(fastest, speed.max())
        still = np.r_[0, (speed < 1e-3).astype(int), 0]
        runs = np.diff(np.flatnonzero(np.diff(still)))[::2]
        longest_stop = max(longest_stop, runs.max(initial=0))
        yaw = np.unwrap(np.arctan2(cams[:, 0, 2], cams[:, 2, 2]))
        yaw_rate = max(yaw_rate, np.abs(np.diff(yaw)).max() * 10.0)
        # The camera sits exactly 1.5 m above the ground, which rises and falls.
        np.testing.assert_allclose(terrain.height(p[:, 0], p[:, 2]) - p[:, 1], 1.5, atol=1e-9)
        grades.append(np.ptp(p[:, 1]))
    assert fastest > 25.0 and longest_stop >= 15  # frames standing still (1.5 s)
    assert yaw_rate > 0.5  # rad/s: sharper than the original world's 0.46
    assert max(grades) > 3.0  # m of climb within a drive


def test_far_ground_on_hills_is_drawn_where_the_rays_meet_it():
    """Each pixel that sees ground sees the first point of its ray on the height field, out to
    hundreds of metres. Fixed-point steps alone drifted there by 10-75 % of the distance on 4-6 %
    hills (p90 beyond 30 m), so far ground slid against the camera's true motion."""
    from ingest.synth.render import GROUND_MAX_M

    shot = _setup(40, 160, 48, 7, None, 0, 1, "train")  # hills up to 4 % grade
    r, road = shot.renderer, shot.renderer.world.road
    far_hits = 0
    for pose in shot.cams[::13]:
        cam = pose[:3, 3].copy()
        cam[1] -= road.height_offset(cam)
        D = pose[:3, :3].astype(np.float32) @ r._rays
        lam = r._cast(cam, D)
        hit = np.flatnonzero(np.isfinite(lam))
        dist = lam[hit] * r._ray_norm[hit]
        assert dist.max() < GROUND_MAX_M
        p = cam[:, None] + lam[hit] * D[:, hit]
        off = road.ground_height(p[0], p[2]) - p[1]  # m, vertical: 0 on the ground
        assert np.quantile(np.abs(off), 0.99) < 0.02 and np.abs(off).max() < 0.5
        far_hits += int((dist > 100).sum())
        # No ground nearer along any ray: sampled at 1 m steps up to the hit, each ray stays
        # above it (a ray dipping under a crest first would have hit the crest).
        for d in np.arange(1.0, 100.0, 1.0):
            before = hit[dist > d + 1.0]
            q = cam[:, None] + d / r._ray_norm[before] * D[:, before]
            assert (road.ground_height(q[0], q[2]) - q[1] > -0.05).all()
    assert far_hits > 50


def test_drivers_slow_down_for_tight_turns_so_short_drives_hold_hairpins():
    """With ``slow_for_turns`` a tight-turn segment brings the speed down to what the lateral
    limit allows there, so the turn reaches its radius (~3.4 degrees a frame at 7 m) instead of
    being cut short by the speed the car happened to have."""
    from ingest.synth.motion import MAX_LAT_ACCEL, DriveStyle, drive
    from ingest.synth.terrain import Terrain

    def yaw_per_frame(slow: bool) -> np.ndarray:
        """|heading change| per frame, degrees, over 8 drives of 160 frames."""
        style = DriveStyle(25.0, 0.1, 3.0, 7.0, slow_for_turns=slow)
        out = []
        for seed in range(8):
            cams = drive(160, seed, 10.0, style, Terrain.flat(), 1.5)
            heading = np.unwrap(np.arctan2(cams[:, 0, 2], cams[:, 2, 2]))
            out.append(np.degrees(np.abs(np.diff(heading))))
        return np.concatenate(out)

    yaw, yaw0 = yaw_per_frame(True), yaw_per_frame(False)
    turn_speed = np.sqrt(MAX_LAT_ACCEL * 7.0)  # 4.2 m/s
    assert yaw.max() > 0.9 * np.degrees(turn_speed / 7.0) / 10.0  # degrees a frame, full radius
    assert np.mean(yaw > 2.5) > 0.05 and np.mean(yaw0 > 2.5) < 0.01  # measured: 11 % and 0


def test_short_drives_hold_standstill_some_start_at_rest():
    """A share of drives waits before pulling away: 160-frame training drives held 3 % standing
    pairs before (a model trained on them never saw a standing car), their 800-frame test logs
    27 %. The draw is the look's last, so every other field keeps its value."""
    from ingest.synth.generate import _poses
    from ingest.synth.randomise import Look

    rest = [draw_look(s, "train").starts_at_rest for s in range(400)]
    assert 0.27 < np.mean(rest) < 0.43  # the family's 0.35
    still = []
    for seed in range(24):
        p = _poses(160, 64, 32, seed, None, 0, 1, "train")[:, :3, 3]
        step = np.linalg.norm(np.diff(p, axis=0), axis=1)
        still.append(np.mean(step < 0.05))
        if draw_look(seed, "train").starts_at_rest:
            assert np.all(step[:20] < 1e-3) and step.max() > 0.3  # 2 s standing, then it drives
        else:
            assert step[0] > 0.3  # rolling from the first frame
    assert np.mean(still) > 0.08
    old = draw_look(6, "train").to_json()
    del old["starts_at_rest"]  # metadata written before the field existed still reads
    assert Look.from_json(old).starts_at_rest is False


def test_the_written_poses_carry_the_mount_pitch_and_height():
    from ingest.synth.motion import DriveStyle, drive
    from ingest.synth.terrain import Terrain

    style = DriveStyle(max_speed=12.0, stop_probability=0.0, min_radius_m=1e4)  # straight
    cams = drive(120, 1, 10.0, style, Terrain.flat(), 1.8, pitch_deg=4.0, roll_deg=-1.0)
    written = np.linalg.inv(cams[0]) @ cams
    rel = np.linalg.inv(written[:-1]) @ written[1:]
    t = rel[:, :3, 3]
    moving = np.linalg.norm(t, axis=1) > 0.2
    pitch = np.degrees(np.arctan2(-t[moving, 1], t[moving, 2]))  # travel direction seen by camera
    np.testing.assert_allclose(pitch, 4.0, atol=0.35)  # (the body pitches a little as it brakes)
    down = cams[:, :3, :3].transpose(0, 2, 1) @ np.array([0.0, 1.0, 0.0])  # gravity, camera frame
    roll = np.degrees(np.arctan2(down[:, 0], down[:, 1]))  # + = rolled clockwise from behind
    np.testing.assert_allclose(roll, -1.0, atol=0.3)
    np.testing.assert_allclose(cams[:, 1, 3], -1.8, atol=1e-12)  # ground at y = 0

    shot = _setup(40, 64, 32, 11, None, 0, 1, "heldout")
    road, c = shot.renderer.world.road, shot.cams[:, :3, 3]
    above = road.ground_height(c[:, 0], c[:, 2]) - c[:, 1]
    np.testing.assert_allclose(above, shot.look.camera_height_m, atol=0.01)
    np.testing.assert_allclose(shot.poses, np.linalg.inv(shot.cams[0]) @ shot.cams, atol=1e-12)


def _traffic_seed(world="train"):
    for seed in range(50):
        shot = _setup(30, 96, 48, seed, None, 0, 1, world)
        if shot.details["vehicles"] > 3:
            return seed, shot
    raise AssertionError("no seed with traffic")


def test_vehicles_move_and_the_camera_does_not_follow_them(monkeypatch):
    from dataclasses import replace

    from ingest.synth import generate

    seed, shot = _traffic_seed()
    world = shot.renderer.world
    on0, xz0 = world.traffic.positions(0.0, world.road)
    on1, xz1 = world.traffic.positions(1.0, world.road)
    both = np.intersect1d(on0, on1)
    assert len(both) > 0
    step = np.linalg.norm(xz1[np.isin(on1, both)] - xz0[np.isin(on0, both)], axis=1)
    np.testing.assert_allclose(step, world.traffic.speed[both], rtol=0.05)  # 1 s at own speed
    # Same camera poses without any traffic at all.
    quiet = replace(shot.look, traffic_per_km=0.0)
    monkeypatch.setattr(generate, "draw_look", lambda s, w, looks=None: quiet)
    calm = _setup(30, 96, 48, seed, None, 0, 1, "train")
    assert calm.details["vehicles"] == 0
    np.testing.assert_array_equal(calm.cams, shot.cams)
    # A parked camera sees the traffic move (and nothing else changes without sensor noise).
    r = shot.renderer
    frames = [r.render(shot.cams[0], time_s=t) for t in np.arange(0.0, 12.0, 0.5)]
    assert max(np.abs(f.astype(int) - frames[0]).max() for f in frames) > 40
    still = [calm.renderer.render(shot.cams[0], time_s=t) for t in (0.0, 5.0)]
    np.testing.assert_array_equal(still[0], still[1])


def test_intrinsics_recorded_are_the_renderers(tmp_path):
    from ingest.mcap.reader import scan_camera_log
    from ingest.synth import generate_log

    for world, seed in (("train", 4), ("heldout", 4)):
        shot = _setup(4, 96, 48, seed, None, 0, 1, world)
        want = shot.look.intrinsics(96, 48)
        assert shot.renderer.intrinsics == pytest.approx(want)
        generate_sequence(tmp_path / world, "00", num_frames=4, width=96, height=48, seed=seed,
                          world=world)  # fmt: skip
        assert open_sequence(tmp_path / world, "00").intrinsics() == pytest.approx(want)
        log = generate_log(tmp_path / world, "00", num_frames=4, width=96, height=48, seed=seed,
                           world=world)  # fmt: skip
        assert scan_camera_log(log).intrinsics == pytest.approx(want)
    assert draw_look(4, "heldout").focal_scale < 0.75  # the families' lenses differ


def test_tunnels_darken_with_a_lagging_auto_exposure():
    from ingest.synth.sensor import exposure_schedule

    dark = np.r_[np.zeros(20), np.ones(40), np.zeros(20)]
    g = exposure_schedule(dark, 1.0, 0.0, 0, 10.0)
    assert g[:20] == pytest.approx(1.0)
    assert 1.0 < g[22] < g[30] < g[59] <= 1.0 / np.sqrt(0.3) + 1e-9  # adapts over ~1 s
    assert g[61] > 1.1  # just out of the tunnel: still over-exposed
    for seed in range(60):  # a drawn tunnel the drive goes through
        shot = _setup(120, 64, 32, seed, None, 0, 1, "train")
        if "tunnel_m" in shot.details and shot.gains.max() > 1.3 * shot.gains.min():
            break
    else:
        raise AssertionError("no drive through a tunnel in 60 seeds")
    inside = int(np.argmax(shot.gains / shot.look.exposure))
    top = shot.render(inside)[:6].astype(float)
    assert top[..., 2].mean() - top[..., 0].mean() < 15  # a ceiling overhead, not blue sky


def test_objects_cast_shadows_away_from_the_sun():
    shot = _setup(30, 64, 32, 2, None, 0, 1, "train")
    world = shot.renderer.world
    assert world.shadows is not None
    sun, sc = world.palette.sun, world.scenery
    tall = np.flatnonzero(sc.radius > 4.0)[:20]
    away = -sun[[0, 2]] / np.linalg.norm(sun[[0, 2]])
    lean = 1.0 / np.tan(np.arcsin(-sun[1]))  # shadow length per metre of height
    beside = sc.centre[tall][:, [0, 2]] + away * (sc.radius[tall, None] * 0.5 * lean + 0.5)
    toward = sc.centre[tall][:, [0, 2]] - away * (sc.radius[tall, None] * 1.5 + 3.0)
    lost = world.shadows.at(beside[:, 0], beside[:, 1]) - world.shadows.at(
        toward[:, 0], toward[:, 1]
    )
    assert lost.mean() > 0.5 * shot.look.object_shadow  # (cloud shadows fall on both sides)


@pytest.mark.parametrize("fmt", ["kitti", "mcap"])
def test_world_flag_reaches_the_store(tmp_path, fmt):
    from core.store import ClipStore
    from ingest.cli import main as ingest_main

    out = tmp_path / "synth"
    argv = ["synth", "--out", str(out), "--format", fmt, "--world", "heldout", "--frames", "3",
            "--size", "64x32", "--seed", "9", "-q"]  # fmt: skip
    assert ingest_main(argv) == 0
    if fmt == "kitti":
        from ingest.from_kitti import ingest_kitti

        ingest_kitti(out, tmp_path / "store", progress=False, workers=1)
    else:
        from ingest.from_mcap import ingest_mcap

        ingest_mcap([out / "00.mcap"], tmp_path / "store", progress=False, workers=1)
    store = ClipStore.open(tmp_path / "store")
    (meta,) = [store.meta(k) for k in store.sequences]
    synth = meta.extra["synth"]
    assert synth["world"] == "heldout" and synth["look"] == draw_look(9, "heldout").to_json()
    assert meta.fx == pytest.approx(draw_look(9, "heldout").intrinsics(64, 32)[0])
    with pytest.raises(SystemExit) as bad:
        ingest_main([*argv[:-3], "--world", "nowhere"])
    assert bad.value.code == 2


def test_looks_flag_reaches_the_store(tmp_path):
    from core.store import ClipStore
    from ingest.cli import main as ingest_main
    from ingest.from_kitti import ingest_kitti

    out = tmp_path / "synth"
    argv = ["synth", "--out", str(out), "--looks", "3", "--frames", "3", "--size", "64x32",
            "--seed", "4", "-q"]  # fmt: skip
    assert ingest_main(argv) == 0
    ingest_kitti(out, tmp_path / "store", progress=False, workers=1)
    store = ClipStore.open(tmp_path / "store")
    (meta,) = [store.meta(k) for k in store.sequences]
    assert meta.extra["synth"]["look"] == draw_look(4, "train", looks=3).to_json()
    assert meta.extra["synth"]["look"]["look_seed"] == 1
    assert ingest_main([*argv[:-1], "--world", "classic", "-q"]) == 1  # no looks to pool


def test_every_drive_of_many_seeds_is_generated_in_bounded_time():
    """Seed 1093 (200 frames) once looped forever planning its stops: the last speed segment
    ended exactly at the drive's end, a zero-length step. Every seed of a wide sweep, both
    families, must plan its drive (each takes milliseconds)."""
    import time

    from ingest.synth.generate import SynthJob

    t0 = time.monotonic()
    for world in ("train", "heldout"):
        for seed in [*range(1000, 1100), *range(0, 300, 7)]:
            poses = SynthJob("x", 200, 64, 32, seed, world=world).poses()
            assert poses.shape == (200, 4, 4) and np.isfinite(poses).all()
    assert time.monotonic() - t0 < 60


def test_the_roadside_family_draws_setback_and_density_and_nothing_else_differs(looks):
    # Issue 26: train-roadside draws how far objects stand back and how dense they are, so
    # object flow is no cue of speed; every other draw is its train twin's. The train and
    # held-out families keep their scenery as it was rendered.
    from dataclasses import replace

    side = [draw_look(s, "train-roadside") for s in range(300)]
    v = np.array([[k.object_setback_m, k.object_density] for k in side])
    assert v[:, 0].min() >= 0.0 and v[:, 0].max() <= 45.0 and np.ptp(v[:, 0]) > 0.8 * 45.0
    assert v[:, 1].min() >= 0.3 and v[:, 1].max() <= 2.0 and np.ptp(v[:, 1]) > 1.2
    for k, twin in zip(side, looks["train"], strict=True):
        assert replace(k, object_setback_m=0.0, object_density=1.0) == twin
    for name in ("train", "heldout"):
        assert all(k.object_setback_m == 0.0 and k.object_density == 1.0 for k in looks[name])
    # records from before the fields existed load at the values that place objects as then
    from ingest.synth.randomise import Look

    new = ("object_setback_m", "object_density")
    old = {k: v for k, v in side[4].to_json().items() if k not in new}
    assert Look.from_json(old).object_setback_m == 0.0 and Look.from_json(old).object_density == 1.0
    with pytest.raises(IngestError, match="unknown world family 'roadside'"):
        draw_look(0, "roadside")


def test_setback_moves_the_roadside_away_and_density_scales_it():
    from dataclasses import replace

    poses = np.tile(np.eye(4), (300, 1, 1))
    poses[:, 2, 3] = np.arange(300) * 1.5  # 450 m straight ahead: the distance to the road is
    base = replace(draw_look(4, "train-roadside"), objects="rural", tunnel=False)  # the setback's
    # (rural: no parked cars, which keep to the shoulder)

    def roadside(setback, density):
        w = World.build(poses, seed=4, look=replace(base, object_setback_m=setback,
                                                     object_density=density))  # fmt: skip
        lat, _ = w.road.locate(w.scenery.centre[:, 0], w.scenery.centre[:, 2])
        return np.abs(lat), w.road.half_width + w.road.shoulder

    kerb, edge = roadside(0.0, 1.0)
    far, _ = roadside(30.0, 1.0)
    dense, _ = roadside(0.0, 2.0)
    # every object stands 30 m further off
    assert np.median(far) > np.median(kerb) + 20.0
    assert np.mean(kerb < edge + 3.0) > 0.2 and np.mean(far < edge + 8.0) < 0.03
    assert 1.5 < len(dense) / len(kerb) < 2.6
    # at 0 m and x1 the scenery is place_scenery's without them, byte for byte (the held-out
    # family's renders did not change: checked against the previous revision by hand)
    from ingest.synth.scenery import place_scenery

    w = World.build(poses, seed=4, look=replace(base, object_setback_m=0.0, object_density=1.0))
    rng = np.random.SeedSequence([4, 0x776F726C64]).spawn(8)[2]
    again = place_scenery(w.road, np.random.default_rng(rng), 4, "rural", set())
    assert np.array_equal(again.corners, w.scenery.corners)
