"""The canonical camera: resampling between pinhole cameras, the flip, the model's camera in its
config / checkpoint / package, calibration at ingest (--fov, CameraInfo), and the issue's test:
one world seen through two cameras gives one trajectory."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
import torch
from factories import make_kitti, make_poses, make_store

from core import geometry
from core.camera import (
    FILL,
    CameraError,
    Pinhole,
    canonical_frame,
    mirror_intrinsics,
    resample,
)
from core.errors import ModelConfigError
from core.geometry import scale_intrinsics
from core.loss import normalise_frames
from core.model import ModelConfig, build_model
from core.store import ClipDataset, ClipSpec, ClipStore, SequenceMeta, StoreWriter
from core.store.codec import encode_image
from trainer import checkpoint as ckpt
from trainer.config import config_from_dict, config_to_dict, load_config


def random_image(w, h, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def blob_image(cam: Pinhole, point, sigma=2.5) -> np.ndarray:
    """A bright Gaussian spot where ``cam`` projects the camera-frame ``point``, on black."""
    ((u, v),) = cam.project(np.asarray(point)[None])
    x, y = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    g = 250 * np.exp(-((x - u) ** 2 + (y - v) ** 2) / (2 * sigma**2))
    return np.repeat(g[..., None], 3, axis=2).round().astype(np.uint8)


def centroid(img: np.ndarray) -> tuple[float, float]:
    w = img[..., 0].astype(np.float64)
    y, x = np.indices(w.shape)
    return float((w * x).sum() / w.sum()), float((w * y).sum() / w.sum())


# ----------------------------------------------------------------------------------------------
# Pinhole


def test_from_fov_is_centred_square_and_round_trips():
    cam = Pinhole.from_fov(90.0, 200, 100)
    assert cam.fx == cam.fy == pytest.approx(100.0)  # half the width over tan(45 deg)
    assert (cam.cx, cam.cy) == (99.5, 49.5) and cam.centred
    assert cam.hfov_deg == pytest.approx(90.0)
    for bad in (0, 180, -5, float("nan")):
        with pytest.raises(CameraError, match="field of view"):
            Pinhole.from_fov(bad, 200, 100)
    with pytest.raises(CameraError, match="focal"):
        Pinhole(0.0, 1.0, 0.0, 0.0, 10, 10)


def test_scaled_is_the_pixel_centre_rule_of_scale_intrinsics():
    cam = Pinhole(718.856, 718.856, 607.1928, 185.2157, 1241, 376)
    small = cam.scaled(640, 192)
    expected = scale_intrinsics(*cam.intrinsics, 640 / 1241, 192 / 376)
    assert small.intrinsics == pytest.approx(expected, abs=1e-12)
    assert small.hfov_deg == pytest.approx(cam.hfov_deg, abs=0.05)
    assert cam.scaled(1241, 376) is cam
    kitti = Pinhole.kitti(1280, 384)
    assert kitti.centred and kitti.fx == pytest.approx(718.856 * 1280 / 1241)


# ----------------------------------------------------------------------------------------------
# resample


def test_same_camera_gives_the_same_image():
    img = random_image(40, 30)
    cam = Pinhole(35.0, 33.0, 17.2, 16.1, 40, 30)
    assert resample(img, cam, cam) is img


@pytest.mark.parametrize("size", [(64, 40), (31, 17), (200, 90), (80, 20)])
def test_a_plain_resize_is_exactly_inter_area(size):
    """A store whose camera is the model's camera resized trains bit for bit as before."""
    img = random_image(97, 53, seed=1)
    src = Pinhole(88.0, 81.0, 40.3, 29.9, 97, 53)
    got = resample(img, src, src.scaled(*size))
    np.testing.assert_array_equal(got, cv2.resize(img, size, interpolation=cv2.INTER_AREA))


@pytest.mark.parametrize(
    "src,dst",
    [
        # off-centre source principal point, shrinking 1.7x into a centred camera
        (Pinhole(170.0, 165.0, 70.0, 55.0, 180, 120), Pinhole(100.0, 100.0, 47.5, 31.5, 96, 64)),
        # enlarging (0.8x) from an off-centre camera with non-square pixels
        (Pinhole(80.0, 90.0, 52.0, 30.0, 110, 70), Pinhole(100.0, 100.0, 63.5, 35.5, 128, 72)),
    ],
)
def test_a_projected_point_lands_where_the_destination_camera_projects_it(src, dst):
    for point in ([0.0, 0.0, 5.0], [0.6, -0.3, 4.0], [-0.7, 0.25, 6.0], [0.2, 0.3, 3.0]):
        got = centroid(resample(blob_image(src, point), src, dst))
        expected = dst.project(np.array([point]))[0]
        assert np.hypot(*(np.array(got) - expected)) < 0.5, (point, got, expected)


def test_outside_the_source_is_black_and_inside_is_not():
    src = Pinhole(60.0, 60.0, 30.0, 20.0, 64, 40)  # narrower than dst: a black frame around it
    dst = Pinhole(60.0, 60.0, 49.5, 29.5, 100, 60)
    img = np.full((40, 64, 3), 200, np.uint8)
    out = resample(img, src, dst)
    # source columns -0.5..63.5 land on dst columns 19..83 (u_dst = u_src + 19.5)
    assert (out[:, :19] == FILL).all() and (out[:, 84:] == FILL).all()
    assert (out[:9] == FILL).all() and (out[50:] == FILL).all()  # rows: v_dst = v_src + 9.5
    assert (out[9:50, 19:84] == 200).all()  # the edge pixels repeat, never fade to black


def test_shrinking_is_anti_aliased():
    """1-pixel stripes seen 2.6x smaller average to grey; bilinear point sampling would alias."""
    img = np.zeros((60, 260, 3), np.uint8)
    img[:, ::2] = 255
    src = Pinhole(260.0, 260.0, 120.0, 29.5, 260, 60)  # off-centre: not a plain resize
    dst = Pinhole(100.0, 100.0, 49.5, 11.5, 100, 24)
    out = resample(img, src, dst)[:, 5:-5].astype(float)
    assert abs(out.mean() - 127.5) < 5 and out.std() < 25  # a 2.6-pixel box of 0/255 stripes
    a = src.fx / dst.fx
    naive = cv2.warpAffine(
        img, np.array([[a, 0, src.cx - dst.cx * a], [0, a, src.cy - dst.cy * a]]), dst.size,
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
    )[:, 5:-5]  # fmt: skip
    assert naive.std() > 3 * out.std()


def test_the_image_must_match_its_camera():
    with pytest.raises(CameraError, match="40x30 but its camera is 64x48"):
        resample(random_image(40, 30), Pinhole.from_fov(60, 64, 48), Pinhole.from_fov(60, 32, 24))
    # the same aspect at another size: the calibration scaled (a log calibrated at full size)
    img = random_image(32, 24)
    got = canonical_frame(img, Pinhole.from_fov(60, 64, 48), Pinhole.from_fov(60, 32, 24), "f")
    np.testing.assert_array_equal(got, img)
    with pytest.raises(CameraError, match="frame 7: resample"):
        canonical_frame(
            random_image(40, 20), Pinhole.from_fov(60, 64, 48), Pinhole.kitti(9, 9), "frame 7"
        )


# ----------------------------------------------------------------------------------------------
# Horizontal flip


def test_hflip_of_a_canonical_image_is_the_mirrored_scene():
    """Flipping the resampled (centred) image gives what the same camera sees of the mirrored
    point, from an off-centre source; flipping the source itself needs the mirrored camera."""
    src = Pinhole(150.0, 150.0, 60.0, 50.0, 160, 110)  # principal point well off-centre
    dst = Pinhole(100.0, 100.0, 47.5, 31.5, 96, 64)
    assert mirror_intrinsics(dst) == dst and mirror_intrinsics(src).cx == 99.0
    for point in ([0.5, 0.2, 4.0], [-0.3, -0.1, 3.0]):
        mirrored = np.array([[-point[0], point[1], point[2]]])
        flipped = resample(blob_image(src, point), src, dst)[:, ::-1]
        assert np.hypot(*(np.array(centroid(flipped)) - dst.project(mirrored)[0])) < 0.5
        # and it equals resampling the mirrored scene rendered by the source camera
        other = resample(blob_image(src, mirrored[0]), src, dst)
        assert np.abs(flipped.astype(int) - other).max() <= 3
        # a flip of the source image is the mirrored scene through mirror_intrinsics(src) only
        raw = blob_image(src, point)[:, ::-1]
        got = centroid(raw)
        assert np.hypot(*(np.array(got) - mirror_intrinsics(src).project(mirrored)[0])) < 0.1
        assert abs(got[0] - src.project(mirrored)[0][0]) > 30  # not the source camera's view


def test_a_training_clip_flips_the_canonical_image(tmp_path):
    """ClipDataset resamples first, then flips: the flipped frames are the plain frames
    mirrored, for a store whose principal point is off-centre."""
    cam = Pinhole(30.0, 30.0, 12.0, 9.0, 32, 24)
    root = make_store(tmp_path / "s", {"a": 8}, width=32, height=24, intrinsics=cam.intrinsics)
    dst = Pinhole.from_fov(70, 24, 18)
    ds = ClipDataset(ClipStore.open(root), spec=ClipSpec(clip_length=3, camera=dst))
    plain, flipped = ds.clip("a", 0), ds.clip("a", 0, hflip=True)
    torch.testing.assert_close(flipped["frames"], plain["frames"].flip(-2))
    assert plain["frames"].shape == (3, 18, 24, 3)


# ----------------------------------------------------------------------------------------------
# Model config, checkpoint, package


def test_model_camera_defaults_to_kitti_at_the_input_size_and_old_configs_load():
    old = {"variant": "onlyCNN", "width": 0.25, "image_width": 320, "image_height": 96}
    cfg = ModelConfig.from_dict(old)  # a config from before the camera was recorded
    assert cfg.camera == Pinhole.kitti(320, 96)
    assert cfg.fx == pytest.approx(718.856 * 320 / 1241) and cfg.cx == 159.5
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    # the trainer's TOML path: the default follows the size given, not ModelConfig()'s
    train = load_config(None, ["model.image_width=320", "model.image_height=96"])
    assert train.model.camera == Pinhole.kitti(320, 96)
    again = config_from_dict(config_to_dict(train))
    assert again.model.camera == train.model.camera


def test_model_camera_must_be_centred_and_valid():
    with pytest.raises(
        ModelConfigError, match=r"'cx' is 600.0 px.*\(image_width - 1\) / 2 = 639.5"
    ):
        ModelConfig(cx=600.0)
    with pytest.raises(ModelConfigError, match=r"'cy' is 36.0 px.*\(image_height - 1\) / 2 = 35.5"):  # fmt: skip
        ModelConfig(image_width=128, image_height=72, cy=36.0)
    with pytest.raises(ModelConfigError, match="'fx' must be > 0"):
        ModelConfig(fx=-1.0)
    with pytest.raises(ModelConfigError, match="'fy' must be a finite"):
        ModelConfig(fy=float("inf"))
    cfg = ModelConfig(image_width=128, image_height=72, fx=90, fy=90)
    assert isinstance(cfg.fx, float) and cfg.camera.hfov_deg == pytest.approx(70.8, abs=0.1)


def test_model_camera_survives_a_checkpoint_and_an_exported_package(tmp_path):
    from deploy.evaluate.checkpoint import load_model
    from deploy.export import export_model
    from deploy.package import read_package
    from deploy.runtime import open_model

    cfg = load_config(
        None,
        [
            "model.width=0.0625",
            "model.image_width=80",
            "model.image_height=72",
            "model.fx=61.5",
            "model.fy=60.25",
            "data.clip_length=3",
        ],
    )
    model = build_model(cfg.model)
    state = {"model": model.state_dict(), "epoch": 1, "step": 1, "config": config_to_dict(cfg)}
    ck = ckpt.save(tmp_path / "run" / ckpt.dir_name(1), state)
    _, loaded = load_model(ck)
    assert loaded.model.camera == Pinhole(61.5, 60.25, 39.5, 35.5, 80, 72)
    assert open_model(ck).camera == loaded.model.camera
    pkg = export_model(ck, "torchscript", tmp_path / "pkg")
    manifest = read_package(pkg).manifest
    assert manifest["input"]["camera"]["fx"] == 61.5 and manifest["config"]["model"]["fy"] == 60.25
    assert read_package(pkg).camera == loaded.model.camera == open_model(pkg).camera
    # a package from before the camera was recorded: the default a config without one gets
    del manifest["input"]["camera"]
    (pkg / "model.json").write_text(json.dumps(manifest))
    assert read_package(pkg).camera == Pinhole.kitti(80, 72)


# ----------------------------------------------------------------------------------------------
# Missing calibration, --fov, CameraInfo


def test_a_sequence_without_calibration_is_refused_naming_it(tmp_path):
    root = make_store(tmp_path / "s", {"a": 6, "nocal": 6}, intrinsics=None)
    store = ClipStore.open(root)
    with pytest.raises(CameraError, match=r"sequence a has no camera calibration.*--fov DEG"):
        ClipDataset(store, ["a"], ClipSpec(clip_length=3, camera=Pinhole.from_fov(60, 32, 16)))
    ClipDataset(store, ["a"], ClipSpec(clip_length=3))  # without a camera: frames as stored
    from trainer.config import check_against_store

    train = load_config(None, ['data.train_sequences=["a[0:3]"]', 'data.val_sequences=["a[3:6]"]'])
    with pytest.raises(CameraError, match=r"sequence a\[0:3\] has no camera calibration"):
        check_against_store(train, store)  # before Ray starts: no worker sees it

    from deploy.evaluate.checkpoint import predict_sequence

    cfg = load_config(None, ["model.width=0.0625", "model.image_width=72", "model.image_height=72"])
    with pytest.raises(CameraError, match="sequence nocal has no camera calibration"):
        predict_sequence(build_model(cfg.model).eval(), cfg, store, "nocal")


def test_ingest_kitti_fov(tmp_path, capsys):
    from ingest.cli import main

    root = make_kitti(tmp_path / "k", {"00": 4, "01": 4}, width=40, height=20)
    (root / "sequences" / "01" / "calib.txt").unlink()
    assert main(["kitti", str(root), "--out", str(tmp_path / "s"), "-q", "--workers", "1"]) == 1
    err = capsys.readouterr().err
    assert "01/calib.txt: missing camera calibration" in err and "--fov DEG" in err
    # --fov is refused where calib.txt is the camera's own
    args = ["kitti", str(root), "--out", str(tmp_path / "s"), "-q", "--workers", "1"]
    assert main([*args, "--fov", "90"]) == 1
    assert "sequence 00 has its own calibration" in capsys.readouterr().err
    assert main([*args, "--sequences", "01", "--fov", "90", "--resize", "20x10"]) == 0
    meta = ClipStore.open(tmp_path / "s").meta("01")
    cam = Pinhole.from_fov(90, 40, 20).scaled(20, 10)
    assert (meta.fx, meta.fy, meta.cx, meta.cy) == pytest.approx(cam.intrinsics)
    assert meta.fx == pytest.approx(10.0) and meta.extra["intrinsics_from"] == "--fov 90.0"
    assert main([*args, "--sequences", "00", "--fov", "200"]) == 1
    assert "--fov: field of view 200.0" in capsys.readouterr().err


def test_ingest_mcap_fov_and_camera_info(tmp_path, capsys):
    from ingest.cli import main
    from ingest.mcap.writer import write_camera_log

    frames = [random_image(48, 32, seed=k) for k in range(4)]
    t = (1_700_000_000_000_000_000 + np.arange(4) * 100_000_000).astype(np.int64)
    write_camera_log(tmp_path / "bare.mcap", frames, t, poses=make_poses(4), image_format="png")
    write_camera_log(
        tmp_path / "ros.mcap", frames, t, poses=make_poses(4), encoding="ros2",
        image_format="png", intrinsics=(40.0, 41.0, 20.0, 14.0),
    )  # fmt: skip
    out = str(tmp_path / "s")
    common = ["--out", out, "-q", "--workers", "1"]
    assert main(["mcap", str(tmp_path / "bare.mcap"), *common]) == 0
    assert "stored without intrinsics" in capsys.readouterr().out
    assert ClipStore.open(out).meta("bare").fx is None
    assert main(["mcap", str(tmp_path / "bare.mcap"), *common, "--fov", "60", "--overwrite"]) == 0
    meta = ClipStore.open(out).meta("bare")
    assert meta.fx == pytest.approx(24 / math.tan(math.radians(30))) and meta.cx == 23.5
    # ROS 2 CameraInfo: K and its size, scaled with --resize; --fov refused beside it
    assert main(["mcap", str(tmp_path / "ros.mcap"), *common, "--fov", "60"]) == 1
    assert "has its own camera calibration" in capsys.readouterr().err
    assert main(["mcap", str(tmp_path / "ros.mcap"), *common, "--resize", "24x16"]) == 0
    meta = ClipStore.open(out).meta("ros")
    expected = Pinhole(40.0, 41.0, 20.0, 14.0, 48, 32).scaled(24, 16)
    assert (meta.fx, meta.fy, meta.cx, meta.cy) == pytest.approx(expected.intrinsics)
    assert (meta.width, meta.height) == (24, 16)


def test_deploy_infer_fov(tmp_path, capsys):
    from deploy.cli import main as deploy
    from ingest.mcap.writer import write_camera_log

    cfg = load_config(None, ["model.width=0.0625", "model.image_width=72", "model.image_height=72"])
    state = {"model": build_model(cfg.model).state_dict(), "epoch": 0, "step": 0}
    ck = ckpt.save(tmp_path / "run" / ckpt.dir_name(0), {**state, "config": config_to_dict(cfg)})
    frames = [random_image(96, 80, seed=k) for k in range(4)]
    t = (1_700_000_000_000_000_000 + np.arange(4) * 100_000_000).astype(np.int64)
    log = tmp_path / "bare.mcap"
    write_camera_log(log, frames, t, image_format="png")
    args = ["infer", str(ck), str(log), "--out", str(tmp_path / "vo"), "-q"]
    assert deploy(args) == 1
    err = capsys.readouterr().err
    assert "bare.mcap: sequence bare has no camera calibration" in err and "--fov DEG" in err
    assert deploy([*args, "--fov", "80"]) == 0
    assert len((tmp_path / "vo" / "bare.txt").read_text().splitlines()) == 4
    write_camera_log(log, frames, t, image_format="png", intrinsics=(70.0, 70.0, 47.5, 39.5))
    assert deploy([*args, "--fov", "80"]) == 1
    assert "has its own camera calibration" in capsys.readouterr().err
    # a KITTI folder's calib.txt is its camera
    root = make_kitti(tmp_path / "k", {"00": 3}, width=96, height=80)
    assert (
        deploy(
            [
                "infer",
                str(ck),
                str(root / "sequences" / "00"),
                "--out",
                str(tmp_path / "k-vo"),
                "-q",
            ]
        )
        == 0
    )


# ----------------------------------------------------------------------------------------------
# The test: one world, two cameras, one trajectory


def _slalom(n: int) -> np.ndarray:
    """(n, 4, 4) poses: speed 0.6-1.4 m per frame, yaw rate +-0.05 rad per frame."""
    k = np.arange(n - 1)
    rel = np.zeros((n - 1, 6))
    rel[:, 2] = 1.0 + 0.4 * np.sin(k / 3.0)
    rel[:, 4] = 0.05 * np.sin(k / 4.0 + 1.0)
    return geometry.compose(geometry.pose6_to_matrix(rel))


def _store_of(root, sequences: dict[str, tuple[list[np.ndarray], Pinhole]], poses) -> ClipStore:
    with StoreWriter(root, frames_per_shard=64) as w:
        for name, (frames, cam) in sequences.items():
            h, wd = frames[0].shape[:2]
            fx, fy, cx, cy = cam.intrinsics
            w.begin_sequence(name, SequenceMeta("synthetic", name, wd, h, fx, fy, cx, cy))
            for k, img in enumerate(frames):
                w.add_frame(k, k * 100_000_000, encode_image(img, "png"), "png", wd, h, poses[k])
    return ClipStore.open(root)


# The renderer leaves 9 NaN pixels in camera B's last frame (ingest/synth, reported upstream);
# they cast to 0 and change nothing measured here.
@pytest.mark.filterwarnings("ignore:invalid value encountered in cast:RuntimeWarning")
def test_one_world_through_two_cameras_gives_one_trajectory(tmp_path):
    """The synthetic world rendered along one path by camera A (KITTI's camera at 0.3x:
    fx 215.7 px at 372 x 113, KITTI's off-centre principal point) and by camera B (1.3x A's
    focal length, 484 x 147, principal point 26 px left of and 3.5 px above the centre). A small
    onlyCNN (width 1/16, 128 x 72 input, canonical camera fx = fy = 150 px, seed 0) is fitted
    for 150 steps to A's frames (~10 s on one core: a random network reacts to the renderer's
    edge detail more than to geometry, so it cannot tell a zoom from a re-render), then run over
    B's store sequence through ``evaluate checkpoint``'s path.

    Tolerance: the composed trajectories' largest position difference must stay within 2 % of
    the 39 m path. Measured with seeds 0-2: 0.15-0.26 m (0.4-0.7 %): the two renders differ
    by ~2 grey levels on edges (different pixel grids, a vignette centred on each principal
    point). The same B frames plainly resized (what the store held before: a sequence claiming
    to be the model's camera resized, which ``resample`` turns into cv2.INTER_AREA) disagree
    by 3.6-7.1 m (9-18 %); the test asks for more than 3x the tolerance."""
    from deploy.evaluate.checkpoint import predict_sequence
    from ingest.synth.render import Renderer
    from ingest.synth.world import World

    torch.set_num_threads(1)  # the fitted weights must not depend on the thread count
    poses = _slalom(40)
    world = World.build(poses, seed=5)
    cam_a = Pinhole(215.66, 215.66, 182.0, 55.2, 372, 113)
    cam_b = Pinhole(1.3 * 215.66, 1.3 * 215.66, 215.0, 70.0, 484, 147)
    renders = {}
    for name, cam in (("A", cam_a), ("B", cam_b)):
        r = Renderer(world, cam.width, cam.height, intrinsics=cam.intrinsics)
        renders[name] = [r.render(p) for p in poses]
    cfg = load_config(
        None,
        [
            'model.variant="onlyCNN"',
            "model.width=0.0625",
            "model.image_width=128",
            "model.image_height=72",
            "model.fx=150.0",
            "model.fy=150.0",
            "model.dropout=0.0",
            f"data.clip_length={len(poses)}",
        ],
    )
    resized_b = cfg.model.camera.scaled(cam_b.width, cam_b.height)
    store = _store_of(
        tmp_path / "store",
        {
            "A": (renders["A"], cam_a),
            "B": (renders["B"], cam_b),
            "B-resized": (renders["B"], resized_b),
        },
        poses,
    )
    # fit to A's clip, as the trainer's ClipDataset gives it
    rel = geometry.matrix_to_pose6(geometry.relative_poses(poses))
    cfg.model.pose_mean = rel.mean(0).tolist()
    cfg.model.pose_std = np.maximum(rel.std(0), 1e-3).tolist()
    torch.manual_seed(0)
    model = build_model(cfg.model)
    spec = ClipSpec(clip_length=len(poses), camera=cfg.model.camera)
    clip = ClipDataset(store, ["A"], spec).clip("A", 0)
    x, y = normalise_frames(clip["frames"][None]), clip["poses"]
    std = torch.tensor(cfg.model.pose_std, dtype=torch.float32)
    opt = torch.optim.Adam(model.parameters(), lr=2e-3)
    for _ in range(150):
        pred, _ = model(x)
        loss = (((pred[0] - y) / std) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()

    def trajectory(name):
        return geometry.compose(predict_sequence(model, cfg, store, name))[:, :3, 3]

    ta, tb, tr = trajectory("A"), trajectory("B"), trajectory("B-resized")
    path = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum()
    tol = 0.02 * path
    assert np.linalg.norm(ta - poses[:, :3, 3], axis=1).max() < tol  # the fit took
    same = np.linalg.norm(tb - ta, axis=1).max()
    plain = np.linalg.norm(tr - ta, axis=1).max()
    assert same < tol, f"resampled B is {same:.2f} m from A (tolerance {tol:.2f} m)"
    assert plain > 3 * tol, f"plain-resized B is only {plain:.2f} m from A"
