"""Robot recordings as ROS writes them, end to end: a rosbag2 folder of split MCAP files with
poses only in the TF tree and a plumb_bob lens; the same recording as a ROS 1 ``.bag`` and as a
sqlite3 rosbag2 folder; ``ingest mcap`` / ``ingest rosbag`` / ``deploy infer`` on each, and the
bad inputs each with its one-line error."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags", reason="rosbags is a dependency (ingest rosbag)")

import robot_bags  # noqa: E402
from factories import shared  # noqa: E402
from test_deploy import tiny_checkpoint  # noqa: E402

from core.store import ClipStore  # noqa: E402
from core.trajectory_io import read_kitti_poses  # noqa: E402
from deploy.infer import infer  # noqa: E402
from ingest.cli import main as ingest_main  # noqa: E402
from ingest.mcap.poses import associate_poses  # noqa: E402

CAM = robot_bags.CAMERA_TOPIC


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    """The recording of the issue (24 frames, 160x96, split in two, TF only, k1 = -0.28), its
    ROS 1 and sqlite3 conversions, and the same drive through an ideal pinhole lens.

    The turn is 0.2 rad/s at 15 m/s: /tf at 50 Hz interpolated linearly (as tf2 does) is off the
    true arc by up to curvature * a * b / 2 for an image a and b metres from its two samples:
    7.7e-5 m here, 1.1e-4 m at 0.3 rad/s, the 1e-4 check's own margin."""
    root = tmp_path_factory.mktemp("bags")
    bag = robot_bags.write_robot_bag(root / "mcap", frames=24, name="drive", yaw_rate=0.2)
    ros1 = robot_bags.to_ros1_bag(bag.path, root / "ros1" / "drive.bag")
    db3 = robot_bags.to_sqlite3(bag.path, root / "db3" / "drive")
    pinhole = robot_bags.write_robot_bag(
        root / "pinhole", frames=24, name="drive", distortion=None, yaw_rate=0.2
    )
    return {"bag": bag, "mcap": bag.path, "ros1": ros1, "db3": db3, "pinhole": pinhole}


def _ingest(args, capsys) -> tuple[int, str]:
    rc = ingest_main(args)
    out = capsys.readouterr()
    return rc, out.out + out.err


def _relative(P: np.ndarray) -> np.ndarray:
    return np.linalg.inv(P[:-1]) @ P[1:]


def test_a_split_rosbag2_folder_ingests_with_camera_poses_from_tf(bags, tmp_path, capsys):
    bag = bags["bag"]
    assert len(bag.files) == 2  # the recording: two splits
    store_dir = tmp_path / "store"
    rc, text = _ingest(
        ["mcap", str(bags["mcap"]), "--out", str(store_dir), "--camera-topic", CAM, "-q"], capsys
    )
    assert rc == 0, text
    store = ClipStore.open(store_dir)
    assert store.sequences == ["drive"]  # named after the folder
    meta = store.meta("drive")
    assert meta.distortion == "plumb_bob" and meta.distortion_coeffs[0] == pytest.approx(-0.28)
    assert meta.extra["recording"] == "rosbag2-mcap"
    assert meta.extra["poses_from"].startswith("TF odom -> base_link -> camera_link")
    assert (meta.fx, meta.fy, meta.cx, meta.cy) == pytest.approx(bag.K)
    np.testing.assert_array_equal(store.timestamps_ns("drive"), bag.stamps_ns)
    P = store.poses("drive")
    assert np.isfinite(P).all()
    # The reader is exact: the TF samples, interpolated by tf2's rule, chained to the camera.
    sampled = bag.motion.base_poses(bag.tf_stamps_ns)
    base, _ = associate_poses(bag.stamps_ns, bag.tf_stamps_ns, sampled, 25_000_000)
    np.testing.assert_allclose(P, base @ bag.T_base_optical, atol=1e-9)
    # ... and the camera's true motion, not base_link's (which differs in the turn).
    np.testing.assert_allclose(_relative(P), _relative(bag.camera_poses), atol=1e-4)
    base_err = np.abs(_relative(bag.base_poses)[:, :3, 3] - _relative(P)[:, :3, 3]).max()
    assert base_err > 1e-2
    # /odom (the only pose topic) names base_link, so without TF it would have labelled every
    # pair with base_link's motion: with --pose-topic it is joined to the camera by /tf_static.
    odom_dir = tmp_path / "odom"
    rc, text = _ingest(
        ["mcap", str(bags["mcap"]), "--out", str(odom_dir), "--camera-topic", CAM,
         "--pose-topic", "/odom", "-q"],
        capsys,
    )  # fmt: skip
    assert rc == 0, text
    Q = ClipStore.open(odom_dir).poses("drive")
    np.testing.assert_allclose(_relative(Q), _relative(bag.camera_poses), atol=1e-4)


def _content(store_dir: Path):
    store = ClipStore.open(store_dir)
    (name,) = store.sequences
    meta = store.meta(name)
    images = [store.image(name, i) for i in range(store.num_frames(name))]
    lens = (meta.fx, meta.fy, meta.cx, meta.cy, meta.width, meta.height, meta.distortion)
    return name, store.timestamps_ns(name), store.poses(name), images, lens, meta


def test_the_same_recording_as_a_ros1_bag_and_a_sqlite3_folder_gives_the_same_store(
    bags, tmp_path, capsys
):
    stores = {}
    for kind in ("mcap", "ros1", "db3"):
        out = tmp_path / kind
        cmd = "mcap" if kind == "mcap" else "rosbag"
        rc, text = _ingest(
            [cmd, str(bags[kind]), "--out", str(out), "--camera-topic", CAM, "-q"], capsys
        )
        assert rc == 0, f"{kind}: {text}"
        stores[kind] = _content(out)
    name, stamps, poses, images, lens, meta = stores["mcap"]
    for kind in ("ros1", "db3"):
        n2, s2, p2, i2, l2, m2 = stores[kind]
        assert n2 == name == "drive"
        np.testing.assert_array_equal(s2, stamps)
        np.testing.assert_allclose(p2, poses, atol=1e-12)
        assert l2 == lens and m2.distortion_coeffs == meta.distortion_coeffs
        assert all(np.array_equal(a, b) for a, b in zip(i2, images, strict=True))
    assert stores["ros1"][5].extra["recording"] == "rosbag1"
    assert stores["db3"][5].extra["recording"] == "rosbag2-sqlite3"


def test_ingest_mcap_refuses_a_bag_and_names_ingest_rosbag(bags, tmp_path, capsys):
    for kind in ("ros1", "db3"):
        rc, text = _ingest(["mcap", str(bags[kind]), "--out", str(tmp_path / "s")], capsys)
        assert rc == 1 and "ingest rosbag" in text and str(bags[kind]) in text
        assert len(text.strip().splitlines()) == 1
    assert not (tmp_path / "s").exists()


def test_list_topics_prints_the_topics_and_the_tf_tree(bags, capsys):
    rc, text = _ingest(["mcap", str(bags["mcap"]), "--list-topics"], capsys)
    assert rc == 0
    assert "rosbag2-mcap, 2 files" in text and CAM in text and "tf" in text
    assert "camera_optical_frame  [static]" in text and "base_link  [dynamic" in text
    rc, text = _ingest(["rosbag", str(bags["ros1"]), "--list-topics"], capsys)
    assert rc == 0 and "rosbag1" in text and "camera_optical_frame" in text


def test_list_topics_on_real_tf_data(capsys):
    path = shared("mcap/evo_nav2_turtlebot.mcap")
    rc, text = _ingest(["mcap", str(path), "--list-topics"], capsys)
    assert rc == 0
    assert (
        "roots: map" in text
        and "odom  [dynamic" in text
        and "oakd_rgb_camera_optical_frame" in text
    )


# -- deploy infer on all three, and the lens --------------------------------------------------


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return tiny_checkpoint(tmp_path_factory.mktemp("model"))


def _pairs(out: Path, name: str = "drive") -> np.ndarray:
    P = read_kitti_poses(out / f"{name}.txt")
    return _relative(P)[:, :3, 3]


def test_deploy_infer_runs_on_each_recording(bags, model, tmp_path):
    got = {}
    for kind in ("mcap", "ros1", "db3"):
        out = tmp_path / kind
        r = infer(model, bags[kind], out, camera_topic=CAM, progress=False, log=lambda *a: None)
        summary = json.loads((out / "summary.json").read_text())
        assert summary["frames"] == 24 and not summary["skipped"], kind
        assert r.outputs
        got[kind] = _pairs(out)
    np.testing.assert_allclose(got["ros1"], got["mcap"], atol=1e-6)
    np.testing.assert_allclose(got["db3"], got["mcap"], atol=1e-6)


@pytest.mark.slow
def test_distorted_frames_infer_like_a_pinhole_render_only_with_their_lens(tmp_path, monkeypatch):
    """The model's per-pair poses on the distorted recording (undistorted with its plumb_bob
    lens) match its poses on the same drive rendered through a pinhole more closely than when
    the same frames are taken as pinhole (a D = 0 calibration).

    The models are random-weight tiny ones (what a test can afford): they react to every
    pixel, not only to motion, so the undistortion's own residual (~1.7 grey levels) moves them
    too and the margin is seed-dependent; measured over seeds 0-4 (PNG frames, no JPEG noise):
    mean |d pose6| with the lens 0.0102, with D = 0 0.0224 (ratio 0.46; per seed 0.73 / 0.49 /
    0.36 / 0.39 / 0.36). Every seed must order them, and the mean must stay below 0.6."""
    import ingest.calibration as calibration
    from core.geometry import matrix_to_pose6

    kw = {"frames": 24, "name": "drive", "yaw_rate": 0.2, "image_format": "png"}
    lens = robot_bags.write_robot_bag(tmp_path / "lens", **kw)
    pinhole = robot_bags.write_robot_bag(tmp_path / "pinhole", distortion=None, **kw)
    quiet = {"camera_topic": CAM, "progress": False, "log": lambda *a: None}
    real = calibration.camera_from_calibration

    def pose6(out: Path) -> np.ndarray:
        return matrix_to_pose6(_relative(read_kitti_poses(out / "drive.txt")))

    errors = []
    for seed in range(5):
        model = tiny_checkpoint(tmp_path / f"model{seed}", seed=seed)
        monkeypatch.setattr(calibration, "camera_from_calibration", real)
        runs = {}
        for what, bag in (("pinhole", pinhole.path), ("lens", lens.path)):
            infer(model, bag, tmp_path / f"{what}{seed}", **quiet)
            runs[what] = pose6(tmp_path / f"{what}{seed}")
        monkeypatch.setattr(  # the same frames, calibrated as if their lens were a pinhole
            calibration,
            "camera_from_calibration",
            lambda msg, topic: replace(real(msg, topic), distortion=None, coeffs=()),
        )
        infer(model, lens.path, tmp_path / f"d0{seed}", **quiet)
        runs["d0"] = pose6(tmp_path / f"d0{seed}")
        err = [np.linalg.norm(runs[k] - runs["pinhole"], axis=1).mean() for k in ("lens", "d0")]
        print(
            f"seed {seed}: per-pair |d pose6| vs the pinhole render: lens {err[0]:.4f}, D=0 {err[1]:.4f}"
        )
        errors.append(err)
    errors = np.array(errors)
    assert (errors[:, 0] < errors[:, 1]).all(), errors
    assert errors[:, 0].mean() < 0.6 * errors[:, 1].mean(), errors


# -- chunks, carrying, resume and checksums across the splits ---------------------------------


@pytest.mark.parametrize("kind", ["mcap", "ros1", "db3"])
def test_chunks_across_the_split_carry_resume_and_verify(bags, tmp_path, kind, capsys):
    """A chunk that spans the two files (or a bag's time range) is carried to a worker as the
    bytes it needs and reads the same rows with the recording gone; the ingest with 2 workers
    and 5-frame shards equals the one-worker store; a rerun is a no-op; verify passes."""
    import pickle
    import shutil

    from ingest.from_mcap import McapOptions, McapSource
    from ingest.recording import KINDS

    src = tmp_path / "src"
    shutil.copytree(bags[kind], src / "drive") if bags[kind].is_dir() else (
        src.mkdir(),
        shutil.copy(bags[kind], src / bags[kind].name),
    )
    path = src / bags[kind].name
    source = McapSource([path], McapOptions(camera_topic=CAM), kinds=KINDS)
    (plan,) = source.plan()
    log = source.logs[plan.name]
    if kind == "mcap":  # frames 8..15 span both splits
        files = {log.locate(int(o))[0] for o in log.frame_offsets[8:16]}
        assert len(files) == 2, files
    want = source.job(plan.name, 8, 15).read_chunk(plan.name, 8, 15)
    job = pickle.loads(pickle.dumps(source.job(plan.name, 8, 15, carry=True)))
    hidden = tmp_path / "hidden"
    src.rename(hidden)
    try:
        got = job.read_chunk(plan.name, 8, 15)
    finally:
        hidden.rename(src)
    assert got["frame"] == want["frame"] == list(range(8, 16))
    assert got["image"] == want["image"] and got["timestamp_ns"] == want["timestamp_ns"]
    cmd = "mcap" if kind == "mcap" else "rosbag"
    args = [cmd, str(path), "--camera-topic", CAM, "-q", "--frames-per-shard", "5"]
    for out, workers in (("one", "1"), ("two", "2")):
        rc, text = _ingest([*args, "--out", str(tmp_path / out), "--workers", workers], capsys)
        assert rc == 0, text
    a, b = _content(tmp_path / "one"), _content(tmp_path / "two")
    np.testing.assert_array_equal(a[2], b[2])
    assert all(np.array_equal(x, y) for x, y in zip(a[3], b[3], strict=True))
    rc, text = _ingest([*args, "--out", str(tmp_path / "two"), "--workers", "2"], capsys)
    assert rc == 0 and "already ingested" in text, text
    rc, text = _ingest(["verify", str(tmp_path / "two")], capsys)
    assert rc == 0, text


# -- bad input: one line naming the file ------------------------------------------------------


def _one_line_error(args, capsys, *needles) -> str:
    rc, text = _ingest(args, capsys)
    assert rc == 1, text
    lines = [line for line in text.strip().splitlines() if line.strip()]
    assert len(lines) == 1, text
    for needle in needles:
        assert str(needle) in lines[0], (needle, lines[0])
    return lines[0]


def test_a_folder_without_metadata_yaml(tmp_path, capsys):
    bag = robot_bags.write_robot_bag(tmp_path, frames=4, name="nometa", supersample=1)
    robot_bags.drop_metadata(bag)
    _one_line_error(
        ["mcap", str(bag.path), "--out", str(tmp_path / "s")], capsys,
        bag.path / "metadata.yaml", "ros2 bag reindex",
    )  # fmt: skip
    assert not (tmp_path / "s").exists()


def test_a_split_file_missing(tmp_path, capsys):
    bag = robot_bags.write_robot_bag(tmp_path, frames=4, name="missing", supersample=1)
    robot_bags.drop_split(bag, 1)
    _one_line_error(
        ["mcap", str(bag.path), "--out", str(tmp_path / "s")], capsys,
        bag.files[1], "split 2 of 2",
    )  # fmt: skip
    assert not (tmp_path / "s").exists()


def test_a_damaged_second_split_names_that_file_and_salvages(tmp_path, capsys):
    bag = robot_bags.write_robot_bag(tmp_path, frames=12, name="damaged", supersample=1)
    file, _ = robot_bags.corrupt_split(bag, 1)
    line = _one_line_error(
        ["mcap", str(bag.path), "--out", str(tmp_path / "s"), "--camera-topic", CAM, "-q"],
        capsys, file, "--salvage",
    )  # fmt: skip
    assert str(bag.files[0]) not in line
    rc, text = _ingest(
        ["mcap", str(bag.path), "--out", str(tmp_path / "s"), "--camera-topic", CAM,
         "--salvage", "-q"],
        capsys,
    )  # fmt: skip
    assert rc == 0, text
    store = ClipStore.open(tmp_path / "s")
    n = store.num_frames("damaged")
    assert 0 < n < 12  # the first split's frames (and any intact chunk of the second)


def test_a_tf_tree_without_a_path_to_the_camera(tmp_path, capsys):
    bag = robot_bags.write_robot_bag(
        tmp_path, frames=4, name="broken", broken_tf=True, supersample=1
    )
    line = _one_line_error(
        ["mcap", str(bag.path), "--out", str(tmp_path / "s"), "--camera-topic", CAM],
        capsys, bag.path,
    )  # fmt: skip
    assert "base_footprint" in line and "odom" in line
    assert not (tmp_path / "s").exists()
    rc, text = _ingest(
        ["mcap", str(bag.path), "--out", str(tmp_path / "s"), "--camera-topic", CAM,
         "--world-frame", "odom", "-q"],
        capsys,
    )  # fmt: skip
    assert rc == 1 and "camera_optical_frame" in text and "--world-frame" in text


def test_an_unknown_distortion_model(tmp_path, capsys):
    bag = robot_bags.write_robot_bag(
        tmp_path, frames=4, name="kb", distortion=("kannala_brandt", (0.1, 0.01, 0.0, 0.0)),
        supersample=1,
    )  # fmt: skip
    _one_line_error(
        ["mcap", str(bag.path), "--out", str(tmp_path / "s"), "--camera-topic", CAM],
        capsys, bag.path, "kannala_brandt", "plumb_bob",
    )  # fmt: skip
    assert not (tmp_path / "s").exists()


def test_a_truncated_ros1_bag_names_the_file(bags, tmp_path, capsys):
    bag = tmp_path / "cut.bag"
    data = bags["ros1"].read_bytes()
    bag.write_bytes(data[: len(data) // 2])  # the index at the end of a ROS 1 bag is gone
    line = _one_line_error(
        ["rosbag", str(bag), "--out", str(tmp_path / "s"), "--camera-topic", CAM], capsys, bag
    )
    assert line.startswith("ingest rosbag: error: ")
    assert not (tmp_path / "s").exists()


def test_training_clips_and_the_classical_vo_baseline_see_the_frames_undistorted(
    bags, tmp_path, capsys
):
    """The store of the distorted recording keeps its lens; training clips (ClipDataset) and
    the classical-VO baseline read its frames through the one resampling step that removes it:
    in the model's camera they are close to the pinhole render of the same drive (and far from
    the frames taken as if pinhole)."""
    import cv2

    from core.camera import Pinhole, canonical_frame
    from core.store import ClipDataset, ClipSpec
    from core.store.clips import sequence_camera
    from deploy.evaluate import baselines

    rc, text = _ingest(
        ["mcap", str(bags["mcap"]), "--out", str(tmp_path / "s"), "--camera-topic", CAM, "-q"],
        capsys,
    )
    assert rc == 0, text
    store = ClipStore.open(tmp_path / "s")
    cam = sequence_camera(store, "drive")
    assert cam.distorted and cam.distortion == "plumb_bob"
    model_camera = Pinhole(90.0, 90.0, 63.5, 39.5, 128, 80)  # centred, inside the lens's view
    ds = ClipDataset(store, spec=ClipSpec(clip_length=3, clip_stride=2, camera=model_camera))
    item = ds[0]
    pos, frames = np.asarray(item["positions"]), np.asarray(item["frames"])
    want = [canonical_frame(store.image("drive", int(p)), cam, model_camera, "t") for p in pos]
    np.testing.assert_array_equal(frames, np.stack(want))
    bare = Pinhole(*cam.intrinsics, cam.width, cam.height)  # the same frames as if pinhole
    pinhole = [
        canonical_frame(bags["pinhole"].frames[int(p)], bare, model_camera, "p") for p in pos
    ]
    as_if = [canonical_frame(store.image("drive", int(p)), bare, model_camera, "d") for p in pos]
    err = np.abs(frames.astype(float) - np.stack(pinhole)).mean()
    err0 = np.abs(np.stack(as_if).astype(float) - np.stack(pinhole)).mean()
    assert err < 0.5 * err0, (err, err0)
    # The VO baseline tracks the frames undistorted into the lens's own pinhole, with its K.
    _, pin = baselines._cameras(store, "drive", cam.width, cam.height)
    assert not pin.distorted and pin.intrinsics == cam.intrinsics
    got = baselines._gray(store, "drive", 3, cam, pin)
    img = canonical_frame(store.image("drive", 3), cam, pin, "vo")
    np.testing.assert_array_equal(got, cv2.cvtColor(img, cv2.COLOR_RGB2GRAY))
    assert (
        np.abs(got.astype(int) - cv2.cvtColor(store.image("drive", 3), cv2.COLOR_RGB2GRAY)).mean()
        > 1
    )
