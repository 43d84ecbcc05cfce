"""``deploy export`` and ``deploy infer``: packages that match PyTorch, streams that match evaluation."""

from __future__ import annotations

import json
import re

import cv2
import numpy as np
import pytest
import torch
from factories import make_kitti, make_poses, make_store

from core.loss import normalise_frames
from core.model import build_model
from core.trajectory_io import read_kitti_poses, read_kitti_poses_indexed, read_tum
from deploy.cli import main
from deploy.evaluate.checkpoint import evaluate_checkpoint, load_model
from deploy.export import export_model
from deploy.package import PackageError, read_package
from deploy.runtime import open_model
from trainer import checkpoint as ckpt
from trainer.config import config_to_dict, load_config

W, H = 80, 72  # the smallest sizes the encoder takes are 65 px


def tiny_checkpoint(root, variant="PoseConvGRU", store="", seed=0):
    """A checkpoint of a random-weight tiny model (what training writes, minus the optimizer)."""
    cfg = load_config(
        None,
        [
            f'model.variant="{variant}"',
            "model.width=0.0625",
            f"model.image_width={W}",
            f"model.image_height={H}",
            "model.dropout=0.0",
            "data.clip_length=4",
            f"data.store={json.dumps(str(store))}",
            'data.val_sequences=["a"]',
        ],
    )
    torch.manual_seed(seed)
    model = build_model(cfg.model)
    with torch.no_grad():  # random init gives poses of ~1e-3: scale them to ~0.1-1 (m, rad)
        model.head.fc2.weight.mul_(100.0)
    state = {"model": model.state_dict(), "epoch": 3, "step": 30, "config": config_to_dict(cfg)}
    return ckpt.save(root / "run" / ckpt.dir_name(3), state)


def synthetic_frames(tmp_path, n=6):
    """Frames of the synthetic driving world (rendered larger, resized as inference does)."""
    from ingest.synth import generate_sequence

    seq = generate_sequence(tmp_path / "synth", "00", num_frames=n, width=128, height=96, seed=2)
    imgs = [cv2.imread(str(p))[..., ::-1] for p in sorted((seq / "image_2").glob("*.png"))]
    return np.stack([cv2.resize(i, (W, H), interpolation=cv2.INTER_AREA) for i in imgs])


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("export")
    ck = tiny_checkpoint(root)
    packages = {fmt: export_model(ck, fmt, root / f"pkg-{fmt}") for fmt in ("torchscript", "onnx")}
    return root, ck, packages


@pytest.mark.parametrize("fmt", ["torchscript", "onnx"])
def test_exported_step_matches_eager_clip_forward(exported, tmp_path, fmt):
    root, ck, packages = exported
    model, _ = load_model(ck)
    runner = open_model(packages[fmt]).runner
    rng = np.random.default_rng(1)
    for frames in (
        rng.integers(0, 256, (7, H, W, 3), dtype=np.uint8),
        synthetic_frames(tmp_path),
    ):
        with torch.no_grad():
            ref, _ = model(normalise_frames(torch.from_numpy(frames)[None]))
        runner.reset()
        got = np.stack([runner.step(frames[i], frames[i + 1]) for i in range(len(frames) - 1)])
        # the recurrent state travels through the exported graph's inputs and outputs
        np.testing.assert_allclose(got, ref[0].double().numpy(), atol=1e-4, rtol=0)
        assert np.abs(ref[0, -1].numpy()).max() > 0.05  # poses of a useful size


def test_package_manifest(exported):
    _, ck, packages = exported
    m = read_package(packages["onnx"]).manifest
    assert m["runtime"] == "onnx" and m["file"] == "model.onnx"
    assert m["input"]["shape"] == [1, H, W, 3] and m["input"]["dtype"] == "uint8"
    assert "x / 255 - 0.5" in m["input"]["normalisation"]
    assert [s["name"] for s in m["state"]] == ["h0", "h1", "h2"]
    assert m["reset_every"] == 3 and m["config"]["model"]["width"] == 0.0625
    assert m["checkpoint"]["sha256"] == ckpt.read_meta(ck)["sha256"]
    assert m["model_version"].startswith("run-epoch0003-")
    import onnx

    graph = onnx.load(str(packages["onnx"] / "model.onnx")).graph
    assert [i.name for i in graph.input] == ["prev", "cur", "h0", "h1", "h2"]
    assert [o.name for o in graph.output] == ["pose", "h0_out", "h1_out", "h2_out"]


def test_only_cnn_exports_without_state(tmp_path):
    ck = tiny_checkpoint(tmp_path, variant="onlyCNN")
    pkg = export_model(ck, "onnx", tmp_path / "cnn")
    assert read_package(pkg).manifest["state"] == []
    f = np.random.default_rng(0).integers(0, 256, (2, H, W, 3), dtype=np.uint8)
    model, _ = load_model(ck)
    with torch.no_grad():
        ref, _ = model(normalise_frames(torch.from_numpy(f)[None]))
    np.testing.assert_allclose(open_model(pkg).runner.step(f[0], f[1]), ref[0, 0], atol=1e-4)


def test_damaged_or_partial_packages_are_refused(exported, tmp_path):
    root, ck, packages = exported
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(packages["torchscript"], bad)
    data = bytearray((bad / "model.ts").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (bad / "model.ts").write_bytes(bytes(data))
    with pytest.raises(PackageError, match="sha256 does not match"):
        read_package(bad)
    (bad / "model.json").unlink()  # an export that died before its manifest
    with pytest.raises(PackageError, match="no model.json"):
        read_package(bad)
    with pytest.raises(PackageError, match="exists; pass --overwrite"):
        export_model(ck, "onnx", packages["onnx"])
    assert main(["export", str(ck), "--format", "onnx", "--out", str(packages["onnx"])]) == 1
    assert not list(packages["onnx"].parent.glob(".*tmp*"))  # no temporary left behind


def test_infer_on_a_store_equals_evaluate_checkpoint(tmp_path, exported):
    store = make_store(tmp_path / "store", {"a": 23}, width=96, height=80)
    ck = tiny_checkpoint(tmp_path, store=store)
    pkg = export_model(ck, "onnx", tmp_path / "pkg")
    for state, reset in (("reset", None), ("carry", 0)):
        (score,) = evaluate_checkpoint(ck, None, ["a"], tmp_path / f"eval-{state}", state=state)
        ref = read_kitti_poses(score.path)
        for model in (pkg, ck):  # the ONNX package and the eager checkpoint
            out = tmp_path / f"vo-{state}-{model.name}"
            assert main(["infer", str(model), str(store), "--sequence", "a", "--out", str(out), "-q"]
                        + (["--state", "carry"] if reset == 0 else [])) == 0  # fmt: skip
            np.testing.assert_allclose(read_kitti_poses(out / "a.txt"), ref, atol=1e-4)
            summary = json.loads((out / "summary.json").read_text())
            assert summary["metrics"]["ate"] == pytest.approx(score.result.ate, rel=1e-4)
            t, P = read_tum(out / "a.tum")
            np.testing.assert_allclose(t, np.arange(23) * 0.1)
            np.testing.assert_allclose(P, ref, atol=1e-4)


def test_infer_kitti_folder_skips_an_undecodable_frame(tmp_path, exported, capsys):
    _, _, packages = exported
    root = make_kitti(tmp_path / "kitti", {"00": 12}, width=W, height=H)
    (root / "sequences" / "00" / "image_2" / "000005.png").write_bytes(b"\x89PNG broken")
    out = tmp_path / "vo"
    seq = root / "sequences" / "00"
    assert main(["infer", str(packages["torchscript"]), str(seq), "--out", str(out), "--mcap-out", "-q"]) == 0  # fmt: skip
    text = capsys.readouterr().out
    assert "skipped frame 5: " in text and "000005.png: not a decodable image" in text
    assert "11 of 12 frames estimated (1 skipped)" in text and "too short for KITTI's" in text
    idx, P = read_kitti_poses_indexed(out / "00.txt")
    assert list(idx) == [0, 1, 2, 3, 4, 6, 7, 8, 9, 10, 11]
    np.testing.assert_allclose(P[0], read_kitti_poses(root / "poses" / "00.txt")[0], atol=1e-9)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["skipped"][0]["frame"] == 5 and summary["estimated"] == 11
    # a source without camera messages to copy: its frames go into the MCAP as JPEG
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    with open(out / "00.mcap", "rb") as f:
        got = {}
        for schema, channel, _, msg in make_reader(
            f, decoder_factories=[DecoderFactory()]
        ).iter_decoded_messages():
            got.setdefault(channel.topic, []).append((schema.name, msg))
    assert {t: len(v) for t, v in got.items()} == {
        "/camera/image": 11,
        "/vo/pose": 11,
        "/tf": 11,
        "/vo/path": 2,
    }
    name, img = got["/camera/image"][0]
    assert name == "foxglove.CompressedImage" and img.format == "jpeg"
    assert cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_COLOR).shape == (H, W, 3)


def test_infer_on_kitti_grayscale_frames_with_the_per_pair_table(tmp_path, exported, capsys):
    """data_odometry_gray's layout (image_0, 1241x376 8-bit PNGs, P0): the frames run as RGB
    with the channel repeated, exactly as their 3-channel copies in image_2 do."""
    import shutil

    from factories import make_kitti_gray

    from core import metrics

    _, _, packages = exported
    model = str(packages["onnx"])
    seq, gray = make_kitti_gray(tmp_path / "gray", n=4)  # KITTI's full size: 3 frame pairs
    assert gray[0].shape == (376, 1241) and cv2.imread(str(seq / "image_0" / "000000.png"), cv2.IMREAD_UNCHANGED).ndim == 2  # fmt: skip
    colour = tmp_path / "colour"
    shutil.copytree(tmp_path / "gray", colour)
    shutil.rmtree(colour / "sequences" / "00" / "image_0")
    (colour / "sequences" / "00" / "image_2").mkdir()
    for i, g in enumerate(gray):
        cv2.imwrite(str(colour / "sequences" / "00" / "image_2" / f"{i:06d}.png"), cv2.merge([g, g, g]))  # fmt: skip
    assert main(["infer", model, str(colour / "sequences" / "00"), "--out", str(tmp_path / "ref"), "-q"]) == 0  # fmt: skip
    ref = read_kitti_poses(tmp_path / "ref" / "00.txt")
    capsys.readouterr()
    for i, args in enumerate(
        ([str(seq), "--camera", "image_0"], [str(seq / "image_0")], [str(seq)])
    ):
        out = tmp_path / f"vo{i}"
        assert main(["infer", model, *args, "--out", str(out), "-q"]) == 0
        np.testing.assert_allclose(read_kitti_poses(out / "00.txt"), ref, atol=1e-9)
    text = capsys.readouterr().out
    assert "note: image_0: grayscale frames; each is repeated into R, G and B" in text
    assert "too short for KITTI's 100-800 m segments, so per frame pair:" in text
    import re

    assert re.search(r"^pair +gt step m +trajectory +t err m +r err deg +scale est/gt", text, re.M)
    assert re.search(r"^2-3 +[0-9.]+ +model ", text, re.M)
    assert re.search(r"^ +constant step +[0-9.]+", text, re.M)
    assert re.search(r"^zero motion +median ", text, re.M)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["metrics"]["segments"] == 0 and "scale_fit" in summary["metrics"]
    gt = read_kitti_poses(tmp_path / "gray" / "poses" / "00.txt")
    want = metrics.pair_errors(gt, ref)
    pairs = summary["pair_errors"]["pairs"]
    assert [p["pair"] for p in pairs] == [[0, 1], [1, 2], [2, 3]]
    np.testing.assert_allclose([p["model"]["t_m"] for p in pairs], want.t_err, rtol=1e-6)
    np.testing.assert_allclose([p["model"]["scale_ratio"] for p in pairs], want.scale_ratio, rtol=1e-6)  # fmt: skip
    assert all(p["zero motion"]["scale_ratio"] == 0 for p in pairs)
    model_median = summary["pair_errors"]["trajectories"]["model"]["median"]
    assert model_median["r_deg"] == pytest.approx(float(np.median(want.r_err)), rel=1e-6)
    # a camera folder with another --camera, and a calib.txt without the P0 row: named
    assert main(["infer", model, str(seq / "image_0"), "--camera", "image_2", "--out", str(out)]) == 1  # fmt: skip
    assert "the image_0 camera folder, but --camera image_2 was given" in capsys.readouterr().err
    calib = seq / "calib.txt"
    calib.write_text("".join(ln + "\n" for ln in calib.read_text().splitlines() if not ln.startswith("P0")))  # fmt: skip
    assert main(["infer", model, str(seq), "--out", str(out), "-q"]) == 1
    assert f"{calib}: no 'P0:' row for camera image_0" in capsys.readouterr().err


def _mcap_log(path, n, bad=(), posed=None):
    """A foxglove MCAP: JPEG frames on /camera/image (``bad`` ones truncated), poses on
    /camera/pose driving 1 m per frame (so 120 frames give KITTI's 100 m segments), for the
    frames in ``posed`` only when given."""
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
    from mcap_protobuf.writer import Writer
    from scipy.spatial.transform import Rotation

    poses = make_poses(n, seed=4)
    rng = np.random.default_rng(0)
    with open(path, "wb") as f, Writer(f) as w:
        for i in range(n):
            img = cv2.GaussianBlur(rng.integers(0, 256, (H, W, 3), dtype=np.uint8), (5, 5), 0)
            data = cv2.imencode(".jpg", img)[1].tobytes()
            t = 1_700_000_000_000_000_000 + i * 100_000_000
            msg = CompressedImage(
                frame_id="cam", data=data[: len(data) // 3] if i in bad else data, format="jpeg"
            )
            msg.timestamp.FromNanoseconds(t)
            w.write_message("/camera/image", msg, log_time=t, publish_time=t)
            if posed is not None and i not in posed:
                continue
            p = PoseInFrame(frame_id="world")
            p.timestamp.FromNanoseconds(t)
            p.pose.position.x, p.pose.position.y, p.pose.position.z = poses[i][:3, 3]
            q = Rotation.from_matrix(poses[i][:3, :3]).as_quat()
            o = p.pose.orientation
            o.x, o.y, o.z, o.w = q
            w.write_message("/camera/pose", p, log_time=t, publish_time=t)
    return poses


def test_infer_scores_the_frames_the_ground_truth_covers(tmp_path, exported, capsys):
    """A pose topic that starts late and stops early (a recorder started after the camera):
    the metrics and the per-pair table cover the frames with ground truth, named by frame."""
    from core import metrics

    _, _, packages = exported
    gt = _mcap_log(tmp_path / "late.mcap", 14, posed=range(4, 11))
    out = tmp_path / "vo"
    assert main(["infer", str(packages["onnx"]), str(tmp_path / "late.mcap"), "--out", str(out), "--fov", "60"]) == 0  # fmt: skip
    text = capsys.readouterr().out
    assert "14 of 14 frames estimated" in text
    assert "note: ground truth covers frames 4-10 of 0-13" in text
    assert re.search(r"^4-5 +[0-9.]+ +model ", text, re.M) and not re.search(r"^3-4 ", text, re.M)
    summary = json.loads((out / "summary.json").read_text())
    pairs = summary["pair_errors"]["pairs"]
    assert [p["pair"] for p in pairs] == [[i, i + 1] for i in range(4, 10)]
    est = read_kitti_poses(out / "late.txt")
    want = metrics.pair_errors(gt[4:11], est[4:11])  # relative errors: no anchoring needed
    np.testing.assert_allclose([p["model"]["t_m"] for p in pairs], want.t_err, rtol=1e-6)
    assert any("ground truth covers frames 4-10" in n for n in summary["notes"])
    ate = metrics.kitti_metrics(gt[4:11], est[4:11], "none").ate
    assert summary["metrics"]["ate"] == pytest.approx(ate, rel=1e-6)


@pytest.mark.slow
def test_infer_mcap_writes_a_foxglove_log(tmp_path, exported, capsys):
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    _, _, packages = exported
    n = 130
    gt = _mcap_log(tmp_path / "drive.mcap", n, bad={7})
    out = tmp_path / "vo"
    # the log has no calibration topic: its camera is given with --fov
    assert main(["infer", str(packages["onnx"]), str(tmp_path / "drive.mcap"), "--out", str(out), "--mcap-out", "--fov", "60", "-q"]) == 0  # fmt: skip
    text = capsys.readouterr().out
    assert "129 of 130 frames estimated (1 skipped)" in text
    assert "skipped frame 7: /camera/image at log time" in text and "JPEG does not decode" in text
    assert "t_rel" in text  # ground truth from the pose topic -> KITTI metrics
    idx, est = read_kitti_poses_indexed(out / "drive.txt")
    assert 7 not in idx and len(idx) == n - 1
    np.testing.assert_allclose(est[0], gt[0], atol=1e-6)

    with open(tmp_path / "drive.mcap", "rb") as f:
        src_images = [m.data for _, _, m in make_reader(f).iter_messages(topics=["/camera/image"])]
    with open(out / "drive.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        assert topics == {
            "/camera/image": "foxglove.CompressedImage",
            "/vo/pose": "foxglove.PoseInFrame",
            "/tf": "foxglove.FrameTransform",
            "/vo/path": "foxglove.PosesInFrame",
        }
        msgs = {t: [] for t in topics}
        for _, channel, message, decoded in reader.iter_decoded_messages():
            msgs[channel.topic].append((message, decoded))
    # the input camera topic is copied byte for byte, the undecodable frame included
    assert [m.data for m, _ in msgs["/camera/image"]] == src_images
    assert len(msgs["/vo/pose"]) == len(msgs["/tf"]) == n - 1
    path = msgs["/vo/path"][-1][1]
    assert len(path.poses) == n - 1 and len(msgs["/vo/path"]) == 13  # every 10 frames + the last
    for k, (m, pose) in enumerate(msgs["/vo/pose"][::20]):
        T = np.eye(4)
        p, o = pose.pose.position, pose.pose.orientation
        from scipy.spatial.transform import Rotation

        T[:3, :3] = Rotation.from_quat([o.x, o.y, o.z, o.w]).as_matrix()
        T[:3, 3] = p.x, p.y, p.z
        np.testing.assert_allclose(T, est[k * 20], atol=1e-6)
        assert (
            pose.frame_id == "world"
            and m.log_time == 1_700_000_000_000_000_000 + idx[k * 20] * 100_000_000
        )
    tf = msgs["/tf"][-1][1]
    assert (tf.parent_frame_id, tf.child_frame_id) == ("world", "camera")
    assert not list(out.glob("*.tmp"))


def test_infer_errors_name_the_input(tmp_path, exported, capsys):
    _, ck, packages = exported
    assert (
        main(["infer", str(tmp_path), str(tmp_path / "x.mcap"), "--out", str(tmp_path / "o")]) == 1
    )
    assert "neither a model package" in capsys.readouterr().err
    assert main(["infer", str(packages["onnx"]), str(tmp_path / "nope.mcap"), "--out", str(tmp_path / "o")]) == 1  # fmt: skip
    assert "nope.mcap: no such file" in capsys.readouterr().err
    store = make_store(tmp_path / "store", {"a": 5, "b": 5}, width=W, height=H)
    assert main(["infer", str(packages["onnx"]), str(store), "--out", str(tmp_path / "o")]) == 1
    assert "name one with --sequence" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["infer", str(packages["onnx"])])
    assert exc.value.code == 2


def test_export_cli_prints_the_package(tmp_path, capsys):
    ck = tiny_checkpoint(tmp_path)
    assert main(["export", str(ck), "--format", "torchscript", "--out", str(tmp_path / "ts")]) == 0
    assert "wrote" in capsys.readouterr().out and (tmp_path / "ts" / "model.ts").is_file()


def test_a_package_runs_with_onnxruntime_alone_as_docs_deploy_md_shows(exported, tmp_path):
    # docs/deploy.md's loop (ONNX Runtime + model.json, nothing of this project) against
    # evaluate checkpoint's trajectory of the same frames.
    import onnxruntime as ort

    _, ck, packages = exported
    m = json.loads((packages["onnx"] / "model.json").read_text())
    sess = ort.InferenceSession(str(packages["onnx"] / "model.onnx"))
    size = (m["input"]["width"], m["input"]["height"])
    frames = list(synthetic_frames(tmp_path, n=9))
    names = [s["name"] for s in m["state"]]
    state = [np.zeros(s["shape"], np.float32) for s in m["state"]]
    prev, pairs, poses = None, 0, []
    for rgb in frames:
        cur = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)[None]
        if prev is not None:
            if pairs == m["reset_every"]:
                state, pairs = [np.zeros_like(s) for s in state], 0
            pose, *state = sess.run(
                None, {"prev": prev, "cur": cur, **dict(zip(names, state, strict=True))}
            )
            pairs += 1
            poses.append(pose[0])
        prev = cur
    model, cfg = load_model(ck)
    T = cfg.data.clip_length
    ref = []
    with torch.no_grad():  # windows of T frames sharing one, each from the zero state
        for start in range(0, len(frames) - 1, T - 1):
            clip = torch.from_numpy(np.stack(frames[start : start + T]))[None]
            ref.append(model(normalise_frames(clip))[0][0].numpy())
    np.testing.assert_allclose(np.stack(poses), np.concatenate(ref), atol=1e-4)
