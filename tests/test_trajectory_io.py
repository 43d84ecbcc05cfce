"""KITTI and TUM trajectory files: round trips and malformed rows."""

import io

import numpy as np
import pytest
from factories import make_poses, shared

from core.errors import PoseFileError
from core.trajectory_io import read_kitti_poses, read_tum, write_kitti_poses, write_tum


def test_kitti_round_trip(tmp_path):
    poses = make_poses(20)
    write_kitti_poses(tmp_path / "p.txt", poses)
    np.testing.assert_allclose(read_kitti_poses(tmp_path / "p.txt"), poses, atol=1e-8)
    buf = io.StringIO()
    write_kitti_poses(buf, poses[:, :3])
    buf.seek(0)
    np.testing.assert_allclose(read_kitti_poses(buf), poses, atol=1e-8)


def test_kitti_indexed_round_trip_for_trajectories_that_skip_frames(tmp_path):
    from core.trajectory_io import read_kitti_poses_indexed

    poses, frames = make_poses(6), np.array([0, 1, 3, 4, 7, 9])
    write_kitti_poses(tmp_path / "p.txt", poses, frames)
    first = (tmp_path / "p.txt").read_text().splitlines()[2].split()
    assert len(first) == 13 and first[0] == "3"
    idx, got = read_kitti_poses_indexed(tmp_path / "p.txt")
    assert idx.tolist() == frames.tolist()
    np.testing.assert_allclose(got, poses, atol=1e-8)
    with pytest.raises(PoseFileError, match="increasing indices"):
        write_kitti_poses(tmp_path / "q.txt", poses, frames[::-1])


def test_tum_round_trip(tmp_path):
    poses, stamps = make_poses(15), np.arange(15) * 0.1 + 1e9
    write_tum(tmp_path / "t.txt", stamps, poses)
    t, p = read_tum(tmp_path / "t.txt")
    np.testing.assert_allclose(t, stamps)
    np.testing.assert_allclose(p, poses, atol=1e-8)


@pytest.mark.parametrize(
    "row,message",
    [
        ("1 0 0 0 0 1 0 0 0 0 1", "12 numbers per row"),
        ("1 0 0 0 0 1 0 0 0 0 1 0 5", "found 13"),
        ("1 0 0 0 0 1 0 x 0 0 1 0", "not a number"),
        ("2 0 0 0 0 1 0 0 0 0 1 0", "not a rotation"),
        ("1 0 0 0 0 1 0 0 0 0 -1 0", "not a rotation"),
        ("1 0 0 nan 0 1 0 0 0 0 1 0", "column 4 is nan"),  # a NaN translation: was read
        ("1 0 0 0 0 1 0 0 0 0 1 inf", "column 12 is inf"),
    ],
)
def test_kitti_malformed(row, message):
    text = "1 0 0 0 0 1 0 0 0 0 1 0\n" + row + "\n"
    with pytest.raises(PoseFileError, match=rf"<stream>:2: .*{message}"):
        read_kitti_poses(io.StringIO(text))


@pytest.mark.parametrize(
    "row,message",
    [
        ("0 1 2 3 0 0 0", "8 numbers"),
        ("0 1 2 3 0 0 0 q", "not a number"),
        ("0 1 2 3 0 0 0 2", "unit"),
        ("0 nan 2 3 0 0 0 1", r"<stream>:2: column 2 is nan"),
        ("inf 1 2 3 0 0 0 1", "column 1 is inf"),
    ],
)
def test_tum_malformed(row, message):
    with pytest.raises(PoseFileError, match=message):
        read_tum(io.StringIO("# comment\n" + row + "\n"))


def test_reads_real_kitti_ground_truth():
    path = shared("kitti_poses/04.txt")
    poses = read_kitti_poses(path)
    assert poses.shape == (271, 4, 4)
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-6)
