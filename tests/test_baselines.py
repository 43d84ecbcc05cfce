"""The report's baselines on the synthetic driving world: zero motion, constant velocity,
classical monocular VO (KLT + essential matrix, ground-truth scale)."""

import numpy as np
import pytest

from core import metrics
from core.store import ClipStore
from deploy.evaluate.baselines import BASELINES, baseline_trajectory, mean_step
from ingest.from_kitti import ingest_kitti
from ingest.synth import generate_sequence


@pytest.fixture(scope="module")
def synth_store(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    for name, seed in (("00", 0), ("01", 1)):
        # The original world: the ranking (and the numbers below) were measured on it; on the
        # randomised families a 160-frame drive can be a tunnel or a stop-and-go crawl.
        generate_sequence(root / "kitti", name, num_frames=160, width=320, height=96, seed=seed,
                          world="classic")  # fmt: skip
    ingest_kitti(root / "kitti", root / "store", progress=False)
    return ClipStore.open(root / "store")


def test_baselines_rank_as_expected(synth_store):
    gt = synth_store.poses("01")
    scores = {}
    for kind in BASELINES:
        traj = baseline_trajectory(kind, synth_store, "01", ["00"])
        assert traj.shape == gt.shape and np.allclose(traj[0], gt[0])
        scores[kind] = metrics.kitti_metrics(gt, traj)
    # never moved: the error is the displacement over the path length (<= 100 % on curves)
    assert 50 < scores["zero_motion"].t_rel <= 100.0 + 1e-9
    assert scores["constant_velocity"].t_rel < scores["zero_motion"].t_rel
    # Geometry on real image motion, with the ground truth's scale, beats both (measured:
    # t_rel 3.4 % vs 10.6 % vs 94 %; r_rel 7.3 vs 46 vs 74 deg/100 m).
    assert scores["classical_vo"].t_rel < scores["constant_velocity"].t_rel
    assert scores["classical_vo"].r_rel < scores["constant_velocity"].r_rel


def test_mean_step_moves_forward(synth_store):
    step = mean_step(synth_store, ["00"])
    assert step[2] > 0.3 and abs(step[0]) < step[2]  # forward along +z, little sideways
