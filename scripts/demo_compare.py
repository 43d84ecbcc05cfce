"""The demo's last step: the trained model against the baselines on the held-out log.

    python scripts/demo_compare.py STORE LOG.mcap EST.txt TRAIN_SEQUENCES_JSON

Ground truth comes from the log's pose topic; zero motion predicts no motion, constant velocity
repeats the mean step of the training sequences (deploy.evaluate.baselines). All three
trajectories start at the first ground-truth pose and are scored without alignment (KITTI
metric). Exit 0 when the model beats both baselines in t_rel and r_rel, else 1.
"""

from __future__ import annotations

import json
import sys

import numpy as np

from core import geometry, metrics
from core.store import ClipStore
from core.trajectory_io import read_kitti_poses_indexed
from deploy.evaluate.baselines import constant_velocity, mean_step, zero_motion
from deploy.sources import open_source


def main(store_path: str, log: str, est_path: str, train: str) -> int:
    gt = open_source(log).gt
    idx, P = read_kitti_poses_indexed(est_path)
    est = np.full_like(gt, np.nan)
    est[idx] = P
    store = ClipStore.open(store_path)
    n = len(gt)
    trajs = {
        "PoseConvGRU (deploy infer)": est,
        "zero motion": geometry.compose(zero_motion(n), gt[0]),
        "constant velocity": geometry.compose(
            constant_velocity(n, mean_step(store, json.loads(train))), gt[0]
        ),
    }
    scores = {k: metrics.kitti_metrics(gt, v) for k, v in trajs.items()}
    print(f"\nheld-out log {log} ({n} frames, never trained or validated on):")
    print(f"  {'':28s} {'t_rel %':>9s} {'r_rel deg/100m':>15s} {'ATE m':>8s}")
    for k, r in scores.items():
        print(f"  {k:28s} {r.t_rel:9.2f} {r.r_rel:15.2f} {r.ate:8.2f}")
    model = scores["PoseConvGRU (deploy infer)"]
    beaten = [
        k
        for k in ("zero motion", "constant velocity")
        if model.t_rel < scores[k].t_rel and model.r_rel < scores[k].r_rel
    ]
    if len(beaten) == 2:
        print("  -> the trained model beats zero motion and constant velocity in t_rel and r_rel")
        return 0
    print(
        "  -> the trained model does NOT beat "
        + " and ".join(k for k in ("zero motion", "constant velocity") if k not in beaten)
        + " in both t_rel and r_rel"
    )
    return 1


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:]))
