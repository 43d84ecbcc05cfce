"""``evaluate poses`` on KITTI and TUM files and folders."""

import json

import numpy as np
import pytest
from factories import make_poses, shared

from core.trajectory_io import write_kitti_poses, write_tum
from deploy.evaluate.cli import main


def scaled(P, s):
    Q = P.copy()
    Q[:, :3, 3] *= s
    return Q


def test_kitti_folders_table_and_json(tmp_path, capsys):
    gt = make_poses(1200, seed=3)  # car-like, ~1 m per frame: long enough for 100-800 m
    (tmp_path / "gt").mkdir()
    (tmp_path / "est").mkdir()
    write_kitti_poses(tmp_path / "gt" / "05.txt", gt)
    write_kitti_poses(tmp_path / "est" / "05.txt", scaled(gt, 0.5))
    assert main(["poses", "--gt", str(tmp_path / "gt"), "--est", str(tmp_path / "est")]) == 0
    out = capsys.readouterr().out
    assert "t_rel %" in out and "05" in out
    # at metric scale half-length steps are ~50 %; the scale view says it is all scale
    head, _, row = out.splitlines()[:3]
    assert head.split()[-5:] == ["t_rel", "%", "(scale-aligned)", "scale", "fit"]
    cells = row.split()
    t_rel, aligned, fit = float(cells[2]), float(cells[-2]), float(cells[-1])
    assert t_rel > 40 and aligned < 1e-3 and fit == pytest.approx(2.0)
    assert main(["poses", "--gt", str(tmp_path / "gt"), "--est", str(tmp_path / "est"), "--json", "--align", "scale"]) == 0  # fmt: skip
    (row,) = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert {"sequence", "t_rel", "r_rel", "ate", "segments"} <= set(row)
    assert row["sequence"] == "05" and row["t_rel"] < 1e-4 and row["scale"] == pytest.approx(2.0)
    assert row["scale_fit"] == pytest.approx(2.0) and row["t_rel_scale_aligned"] == row["t_rel"]


def test_tum_files_match_by_time(tmp_path, capsys):
    gt = make_poses(900, seed=1)
    t = np.arange(900) * 0.1
    write_tum(tmp_path / "gt.tum", t, gt)
    write_tum(tmp_path / "est.tum", t[::2] + 0.003, gt[::2])  # every other frame, 3 ms late
    assert main(["poses", "--gt", str(tmp_path / "gt.tum"), "--est", str(tmp_path / "est.tum"), "--json"]) == 0  # fmt: skip
    row = json.loads(capsys.readouterr().out)
    assert row["estimated_frames"] == 450 and row["t_rel"] < 1e-3


def test_bad_inputs_say_which_file(tmp_path, capsys):
    write_kitti_poses(tmp_path / "gt.txt", make_poses(20))
    (tmp_path / "est.txt").write_text("1 2 3\n")
    assert (
        main(["poses", "--gt", str(tmp_path / "gt.txt"), "--est", str(tmp_path / "est.txt")]) == 1
    )
    err = capsys.readouterr().err
    assert err.startswith("evaluate poses: error:") and "est.txt:1" in err
    write_kitti_poses(tmp_path / "long.txt", make_poses(30))
    assert (
        main(["poses", "--gt", str(tmp_path / "gt.txt"), "--est", str(tmp_path / "long.txt")]) == 1
    )
    assert "past the ground truth" in capsys.readouterr().err


def test_published_result_from_the_command_line(capsys):
    folder = shared("kitti_poses")
    est = folder / "example_predictions" / "example_1" / "10.txt"
    assert main(["poses", "--gt", str(folder / "10.txt"), "--est", str(est), "--json"]) == 0
    row = json.loads(capsys.readouterr().out)
    assert row["t_rel"] == pytest.approx(2.293174, abs=5e-7) and row["segments"] == 464


def test_evaluate_checkpoint_writes_and_scores_trajectories(tmp_path, capsys):
    import torch
    from trainer_setup import tiny_config, tiny_store

    from core.loss import normalise_frames
    from core.store import ClipStore
    from core.trajectory_io import read_kitti_poses
    from deploy.evaluate.checkpoint import load_model, predict_sequence
    from trainer.loop import LocalContext, run

    store = tiny_store(tmp_path / "store")
    cfg = tiny_config(store, tmp_path / "run", "epochs=1")
    run(cfg, LocalContext(tmp_path / "run"), log=lambda s: None)
    ck = tmp_path / "run" / "epoch_0000"
    args = ["checkpoint", str(ck), "--store", str(store), "--out", str(tmp_path / "eval"), "--json"]
    assert main(args) == 0
    (row,) = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert row["sequence"] == "v" and row["frames"] == 17 and np.isfinite(row["ate"])
    traj = read_kitti_poses(tmp_path / "eval" / "v.txt")
    s = ClipStore.open(store)
    assert traj.shape == (17, 4, 4)
    np.testing.assert_allclose(traj[0], s.poses("v")[0], atol=1e-6)  # starts on the ground truth
    # --state carry over windows of T = 3 equals one pass of the model over the whole sequence.
    model, c = load_model(ck)
    rel = predict_sequence(model, c, s, "v", state="carry")
    frames = torch.from_numpy(np.stack([s.image("v", i) for i in range(17)]))[None]
    with torch.no_grad():
        whole, _ = model(normalise_frames(frames))
    from core.geometry import pose6_to_matrix

    np.testing.assert_allclose(rel, pose6_to_matrix(whole[0].double().numpy()), atol=1e-5)
    reset = predict_sequence(model, c, s, "v", state="reset")
    assert reset.shape == rel.shape and not np.allclose(reset, rel)  # the state matters


def test_a_nan_row_is_an_error_and_missing_frames_are_in_the_table(tmp_path, capsys):
    """A NaN in one row scored as t_rel 0.0000 % once (the row was dropped silently)."""
    gt = make_poses(271, seed=2)
    write_kitti_poses(tmp_path / "gt.txt", gt)
    est = gt.copy()
    est[100, 0, 3] = np.nan
    write_kitti_poses(tmp_path / "est.txt", est)
    args = ["poses", "--gt", str(tmp_path / "gt.txt"), "--est", str(tmp_path / "est.txt")]
    assert main(args) == 1
    assert "est.txt:101: column 4 is nan" in capsys.readouterr().err
    frames = np.delete(np.arange(271), 100)
    write_kitti_poses(tmp_path / "est.txt", np.delete(gt, 100, axis=0), frames=frames)
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "270/271" in out and "lacks 1 of 271 frames" in out


def test_a_binary_or_empty_file_is_a_named_error(tmp_path, capsys):
    (tmp_path / "b.txt").write_bytes(bytes(range(128, 256)) * 4)
    (tmp_path / "e.txt").write_text("")
    write_kitti_poses(tmp_path / "gt.txt", make_poses(20))
    for est, message in (("b.txt", "b.txt: not a text pose file (byte 0"),
                         ("e.txt", "no finite pose")):  # fmt: skip
        args = ["poses", "--gt", str(tmp_path / "gt.txt"), "--est", str(tmp_path / est)]
        assert main(args) == 1
        assert message in capsys.readouterr().err
