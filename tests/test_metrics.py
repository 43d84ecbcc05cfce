"""KITTI odometry metric, ATE, RPE: worked examples and the devkit's numbers on real files."""

import numpy as np
import pytest
from factories import SHARED_DATA, shared

from core import metrics
from core.errors import GeometryError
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
    with pytest.raises(GeometryError, match=r"estimate has shape \(10, 4, 4\) but the ground truth \(400, 4, 4\): one pose per ground-truth frame"):  # fmt: skip
        metrics.kitti_segments(gt, est[:10])
    with pytest.raises(GeometryError, match=r"alignment 'affine': expected one of \('none', 'scale'"):  # fmt: skip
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
    shared("kitti_poses")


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


def _noisy(gt: np.ndarray, seed: int) -> np.ndarray:
    """``gt`` with seeded rotation and translation noise in every relative pose."""
    from core.geometry import compose, relative_poses

    rng = np.random.default_rng(seed)
    rel = relative_poses(gt)
    noise = pose6_to_matrix(np.concatenate(
        [0.05 * rng.standard_normal((len(rel), 3)), 0.002 * rng.standard_normal((len(rel), 3))], 1
    ))  # fmt: skip
    return compose(rel @ noise, gt[0])


def test_scale_view_separates_a_scale_error_from_a_shape_error():
    from factories import make_poses

    gt = make_poses(600, seed=3)
    shape = _noisy(gt, seed=4)  # right scale, wrong shape
    short = shape.copy()
    short[:, :3, 3] *= 0.5  # the same shape, every step half as long
    a, b = metrics.kitti_metrics(gt, shape), metrics.kitti_metrics(gt, short)
    assert b.t_rel > 5 * a.t_rel  # at metric scale the short one is far worse ...
    # ... but its scale-aligned t_rel is the same shape error, and the fit says "x2"
    assert b.t_rel_scale_aligned == pytest.approx(a.t_rel_scale_aligned, rel=1e-9)
    assert b.scale_fit == pytest.approx(2 * a.scale_fit, rel=1e-12)
    assert a.scale_fit == pytest.approx(1.0, abs=0.05)
    assert b.r_rel == pytest.approx(a.r_rel, rel=1e-12)  # rotation does not see scale
    # the cheap view equals what --align scale computes the long way
    s = metrics.kitti_metrics(gt, short, "scale")
    assert b.t_rel_scale_aligned == pytest.approx(s.t_rel, rel=1e-9)
    assert b.ate_scale_aligned == pytest.approx(s.ate, rel=1e-9)
    assert s.scale_fit == pytest.approx(s.scale) and s.t_rel_scale_aligned == s.t_rel
    for how in ("se3", "sim3"):  # the view is of the unaligned estimate, whatever align was
        r = metrics.kitti_metrics(gt, short, how)
        assert r.scale_fit == b.scale_fit and r.t_rel_scale_aligned == b.t_rel_scale_aligned
    d = b.as_dict()
    assert d["scale_fit"] == b.scale_fit and d["t_rel_scale_aligned"] == b.t_rel_scale_aligned


def test_scale_view_of_an_estimate_that_does_not_move():
    gt = straight(300)
    zero = np.tile(np.eye(4), (300, 1, 1))
    r = metrics.kitti_metrics(gt, zero)
    assert np.isnan(r.scale_fit)  # no factor makes it move
    assert r.t_rel_scale_aligned == pytest.approx(r.t_rel) and r.t_rel > 99
    assert np.isnan(metrics.kitti_metrics(gt, zero, "scale").scale_fit)


def test_pair_errors_on_known_motions():
    gt = straight(6, step=2.0)
    est = gt.copy()
    est[:, :3, 3] *= 0.75  # a pure scale error: every step 1.5 m instead of 2
    e = metrics.pair_errors(gt, est)
    assert len(e) == 5
    np.testing.assert_allclose(e.t_err, 0.5, rtol=1e-12)
    np.testing.assert_allclose(e.scale_ratio, 0.75, rtol=1e-12)
    np.testing.assert_allclose(e.step, 2.0)
    assert np.all(e.r_err == 0)  # no rotation error from a scale error
    # a yaw of 0.01 rad per pair on the right step: rotation error, ratio 1
    rel = pose6_to_matrix(np.array([0, 0, 2.0, 0, 0.01, 0]))
    turn = [np.eye(4)]
    for _ in range(5):
        turn.append(turn[-1] @ rel)
    e = metrics.pair_errors(gt, np.stack(turn))
    np.testing.assert_allclose(e.r_err, np.degrees(0.01), rtol=1e-9)
    np.testing.assert_allclose(e.scale_ratio, 1.0, rtol=1e-12)
    np.testing.assert_allclose(e.t_err, 0.0, atol=1e-12)  # same relative translation
    # a sideways step of the right length: ratio 1, translation error |(1, 0, 0) - (0, 0, 2)|
    side = gt.copy()
    side[:, 0, 3], side[:, 2, 3] = np.arange(6) * 2.0, 0.0
    e = metrics.pair_errors(gt, side)
    np.testing.assert_allclose(e.t_err, np.sqrt(8.0), rtol=1e-12)
    np.testing.assert_allclose(e.scale_ratio, 1.0)
    # standing still: no ratio; a missing frame: NaN in both pairs that touch it
    still = np.tile(np.eye(4), (4, 1, 1))
    assert np.isnan(metrics.pair_errors(still, still).scale_ratio).all()
    est[2] = np.nan
    e = metrics.pair_errors(gt, est)
    assert np.isnan(e.t_err[[1, 2]]).all() and np.isfinite(e.t_err[[0, 3, 4]]).all()


def test_pair_table_and_baselines():
    from core.pair_table import pair_summary, pair_table
    from deploy.evaluate.baselines import pair_baselines

    gt = straight(5, step=1.5)
    gt[3:, 0, 3] += 0.5  # one sideways jump: constant step gets that pair wrong
    est = gt.copy()
    est[:, :3, 3] *= 2.0
    base = pair_baselines(gt)
    assert list(base) == ["zero motion", "constant step"]
    np.testing.assert_allclose(base["zero motion"], np.tile(gt[0], (5, 1, 1)))
    mean = metrics.step_lengths(gt).mean()
    np.testing.assert_allclose(np.diff(base["constant step"][:, 2, 3]), mean)  # along +z
    errors = {"model": metrics.pair_errors(gt, est)}
    errors |= {k: metrics.pair_errors(gt, v) for k, v in base.items()}
    np.testing.assert_allclose(errors["zero motion"].t_err, errors["zero motion"].step)
    assert (errors["zero motion"].scale_ratio == 0).all()
    text = pair_table(errors)
    lines = text.splitlines()
    assert lines[0].split() == ["pair", "gt", "step", "m", "trajectory", "t", "err", "m", "r",
                                "err", "deg", "scale", "est/gt"]  # fmt: skip
    assert lines[2].split() == ["0-1", "1.500", "model", "1.500", "0.000", "2.000"]
    assert lines[3].split() == ["zero", "motion", "1.500", "0.000", "0.000"]
    assert lines[4].split()[:2] == ["constant", "step"]
    assert any(ln.startswith("zero motion") and " max " in ln for ln in lines)
    assert len(lines) == 2 + 4 * 3 + 1 + 2 + 9  # 4 pairs x 3 lines, a gap, the summary
    assert "0-1" not in pair_table(errors, max_rows=3)  # long: the summary only
    s = pair_summary(errors)
    assert s["trajectories"]["model"]["median"]["scale_ratio"] == pytest.approx(2.0)
    assert s["pairs"][0]["pair"] == [0, 1] and s["pairs"][0]["model"]["scale_ratio"] == 2.0
    assert "pairs" not in pair_summary(errors, max_rows=3)
