"""KITTI odometry metric, ATE, RPE: worked examples and the devkit's numbers on real files."""

import numpy as np
import pytest
from factories import SHARED_DATA

from core import metrics
from core.geometry import pose6_to_matrix
from core.trajectory_io import read_kitti_poses, read_kitti_poses_indexed

KITTI = SHARED_DATA / "kitti_poses"


def straight(n: int, step: float = 1.0) -> np.ndarray:
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, 2, 3] = np.arange(n) * step
    return P


def test_scale_error_worked_by_hand():
    gt = straight(1000)
    est = gt.copy()
    est[:, :3, 3] *= 1.1
    seg = metrics.kitti_segments(gt, est)
    # 1 m per frame: the end frame of a length-L segment is f + L + 1 (first d > d_f + L), so
    # the segment really spans L + 1 metres and the estimate overshoots it by 10 %.
    expect = 0.1 * (seg.length + 1) / seg.length
    np.testing.assert_allclose(seg.t_err, expect, rtol=1e-12)
    assert np.all(seg.r_err == 0)
    np.testing.assert_allclose(seg.speed, seg.length / (0.1 * (seg.length + 2)))
    # starts every 10th frame; a start f has a segment of length L iff f + L + 1 <= 999
    starts = np.arange(0, 1000, 10)
    assert len(seg) == sum(int(((starts + L + 1) <= 999).sum()) for L in metrics.LENGTHS)
    r = metrics.kitti_metrics(gt, est)
    assert r.t_rel == pytest.approx(100 * expect.mean()) and r.r_rel == 0
    assert metrics.kitti_metrics(gt, est, "scale").t_rel < 1e-9  # scale alignment removes it
    assert metrics.kitti_metrics(gt, est, "sim3").t_rel < 1e-9


def test_rotation_drift_worked_by_hand():
    gt = straight(300)
    rel = np.array([0, 0, 1.0, 0, 0.001, 0])  # 1 m forward, 1 mrad yaw per frame
    est = np.array([np.eye(4)])
    for _ in range(299):
        est = np.concatenate([est, (est[-1] @ pose6_to_matrix(rel))[None]])
    seg = metrics.kitti_segments(gt, est)
    L = seg.length
    np.testing.assert_allclose(seg.r_err, 0.001 * (L + 1) / L, rtol=1e-9)
    t, r = metrics.rpe(gt, est)
    np.testing.assert_allclose(r, np.degrees(0.001), rtol=1e-9)
    assert t.shape == (299,) and np.all(t < 1e-3)


def test_missing_frames_and_errors():
    gt = straight(400)
    est = gt.copy()
    est[:5] = np.nan  # like a result file that starts at frame 5
    seg = metrics.kitti_segments(gt, est)
    assert len(seg) and seg.first.min() >= 10
    assert metrics.kitti_metrics(gt, est).ate == 0
    with pytest.raises(Exception, match="one pose per"):
        metrics.kitti_segments(gt, est[:10])
    with pytest.raises(Exception, match="alignment"):
        metrics.align(gt, est, "affine")
    short = metrics.kitti_metrics(straight(50), straight(50))
    assert short.segments == 0 and np.isnan(short.t_rel)


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(50, 3))
    R = pose6_to_matrix([0, 0, 0, 0.3, -0.2, 0.5])[:3, :3]
    dst = 2.5 * src @ R.T + np.array([1.0, -2.0, 3.0])
    R2, t2, s2 = metrics.umeyama(src, dst, with_scale=True)
    np.testing.assert_allclose(R2, R, atol=1e-10)
    assert s2 == pytest.approx(2.5) and np.allclose(t2, [1, -2, 3])


ORACLE = [  # file, sequence, align, t_rel %, r_rel deg/100m, ATE m (kitti_poses/SOURCES.md)
    ("example_1/09", "09", "none", 2.606843, 0.287707, 17.919),
    ("example_1/10", "10", "none", 2.293174, 0.369335, 9.035),
    ("example_1/09", "09", "scale", 2.666442, 0.287707, 17.883),
    ("example_1/10", "10", "scale", 2.283898, 0.369335, 9.032),
    ("example_1/09", "09", "sim3", 2.527535, 0.287707, 10.729),
    ("example_1/10", "10", "sim3", 2.221192, 0.369335, 3.356),
    ("example_0/09", "09", "none", 72.109182, 0.249056, 349.640),
    ("example_0/10", "10", "none", 82.069971, 0.304590, 425.382),
    ("example_0/09", "09", "scale", 2.866391, 0.249056, 10.639),
    ("example_0/10", "10", "scale", 3.902146, 0.304590, 12.935),
    ("example_0/09", "09", "sim3", 2.884113, 0.249056, 8.387),
    ("example_0/10", "10", "sim3", 3.297840, 0.304590, 6.630),
    ("evo_seq00/KITTI_00_ORB", "00", "none", 0.699729, 0.253330, 7.790),
    ("evo_seq00/KITTI_00_SPTAM", "00", "none", 1.486961, 0.557706, 9.225),
]


def _need_shared():
    if not KITTI.is_dir():
        pytest.skip(f"{KITTI} missing: the shared KITTI ground truth is not beside the project")


@pytest.mark.parametrize(("name", "seq", "how", "t_rel", "r_rel", "ate"), ORACLE)
def test_matches_the_devkit_on_published_trajectories(name, seq, how, t_rel, r_rel, ate):
    _need_shared()
    gt = read_kitti_poses(KITTI / f"{seq}.txt")
    idx, P = read_kitti_poses_indexed(KITTI / "example_predictions" / f"{name}.txt")
    est = np.full_like(gt, np.nan)
    est[idx] = P
    r = metrics.kitti_metrics(gt, est, how)
    # The table gives 6 decimals: within its rounding, i.e. ~1e-6 relative.
    assert r.t_rel == pytest.approx(t_rel, rel=1e-6, abs=5e-7)
    assert r.r_rel == pytest.approx(r_rel, rel=1e-6, abs=5e-7)
    assert r.ate == pytest.approx(ate, abs=5e-4)


def test_segment_counts_and_speed_of_a_long_sequence():
    _need_shared()
    for seq, n in {"03": 184, "04": 43, "05": 1806, "06": 570, "07": 317, "10": 464}.items():
        gt = read_kitti_poses(KITTI / f"{seq}.txt")
        assert metrics.kitti_metrics(gt, gt).segments == n, seq
    gt = read_kitti_poses(KITTI / "00.txt")  # 4541 frames (scored in ~20 ms here)
    r = metrics.kitti_metrics(gt, gt)
    assert r.t_rel < 1e-12 and set(r.by_length) == set(metrics.LENGTHS)
    assert r.by_speed and all(v[2] >= 3 for v in r.by_speed.values())
