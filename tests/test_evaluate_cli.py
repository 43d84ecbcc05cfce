"""``evaluate poses`` on KITTI and TUM files and folders."""

import json

import numpy as np
import pytest
from factories import SHARED_DATA, make_poses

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
    assert main(["poses", "--gt", str(tmp_path / "gt"), "--est", str(tmp_path / "est"), "--json", "--align", "scale"]) == 0  # fmt: skip
    (row,) = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert {"sequence", "t_rel", "r_rel", "ate", "segments"} <= set(row)
    assert row["sequence"] == "05" and row["t_rel"] < 1e-4 and row["scale"] == pytest.approx(2.0)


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
    folder = SHARED_DATA / "kitti_poses"
    if not folder.is_dir():
        pytest.skip(f"{folder} missing: the shared KITTI ground truth is not beside the project")
    est = folder / "example_predictions" / "example_1" / "10.txt"
    assert main(["poses", "--gt", str(folder / "10.txt"), "--est", str(est), "--json"]) == 0
    row = json.loads(capsys.readouterr().out)
    assert row["t_rel"] == pytest.approx(2.293174, abs=5e-7) and row["segments"] == 464
