"""The demo's last step: the trained model against the baselines on the held-out log.

    python scripts/demo_compare.py STORE SEQUENCE EST.txt TRAIN_SEQUENCES_JSON [--json OUT]

STORE holds the held-out log as test sequence SEQUENCE (ingested for scoring only: it is in no
training or validation list); EST.txt is what `deploy infer` wrote for the log. Zero motion
predicts no motion, constant velocity repeats the mean step of the training sequences, classical
VO is two-frame geometry (KLT + essential matrix, ground-truth scale per pair) on the same frames
(deploy.evaluate.baselines). Every trajectory starts at the first ground-truth pose and is scored
without alignment (KITTI metric); t_rel after scale alignment and the fitted scale (gt / est)
are printed beside it, so an error of scale shows apart from one of shape. The gate stays on the
metric-scale numbers: deployed, nothing rescales the model's output.

The gate (exit 0, else 1): the model's t_rel at most half of constant velocity's, and its r_rel
below both zero motion's and constant velocity's. Classical VO is printed to show where a learned
model stands against geometry; it is not gated on.

``--generalisation``: SEQUENCE is of the held-out world family (``ingest synth --world
heldout``); the same table is printed, labelled as the generalisation test, and nothing is gated
(exit 0): how far a model trained on one family carries to another is what it measures.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from core import metrics
from core.store import ClipStore
from core.text import number
from core.trajectory_io import read_kitti_poses_indexed
from deploy.evaluate.baselines import baseline_trajectory

T_REL_FRACTION = 0.5
"""The model's t_rel must be at most this fraction of constant velocity's."""


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("store")
    p.add_argument("sequence")
    p.add_argument("est")
    p.add_argument("train", help="JSON list of the training sequences (constant velocity)")
    p.add_argument("--json", help="write the figures and the verdict here")
    p.add_argument(
        "--generalisation",
        action="store_true",
        help="SEQUENCE is of the held-out world family: print it as the generalisation test "
        "and gate nothing (exit 0)",
    )
    a = p.parse_args(argv)
    store = ClipStore.open(a.store)
    gt = store.poses(a.sequence)
    idx, P = read_kitti_poses_indexed(a.est)
    est = np.full_like(gt, np.nan)
    est[idx] = P
    train = json.loads(a.train)
    trajs = {"PoseConvGRU (deploy infer)": est}
    for kind in ("zero_motion", "constant_velocity", "classical_vo"):
        trajs[kind.replace("_", " ")] = baseline_trajectory(kind, store, a.sequence, train)
    scores = {k: metrics.kitti_metrics(gt, v) for k, v in trajs.items()}
    n = len(gt)
    if a.generalisation:
        print(
            f"\ngeneralisation test: sequence {a.sequence} of the held-out world family ({n} "
            "frames; its own textures, objects and camera range, never drawn for training):"
        )
    else:
        print(f"\nheld-out log {a.sequence} ({n} frames, never trained or validated on):")
    print(
        f"  {'':28s} {'t_rel %':>9s} {'t_rel % (scale-aligned)':>24s} {'scale fit':>10s} "
        f"{'r_rel deg/100m':>15s} {'ATE m':>8s}"
    )
    for k, r in scores.items():
        print(
            f"  {k:28s} {r.t_rel:9.2f} {r.t_rel_scale_aligned:24.2f} {number(r.scale_fit):>10s} "
            f"{r.r_rel:15.2f} {r.ate:8.2f}"
        )
    print(
        "  (t_rel at metric scale, as gated; scale-aligned after the least-squares scale fit "
        "gt / est: a monocular model's scale is a learned prior)"
    )
    model = scores["PoseConvGRU (deploy infer)"]
    zero, cv = scores["zero motion"], scores["constant velocity"]
    checks = {}  # --generalisation: reported, not gated (see the module docstring)
    if not a.generalisation:
        checks = {
            f"t_rel <= {T_REL_FRACTION:g} x constant velocity's ({T_REL_FRACTION * cv.t_rel:.2f})": (
                model.t_rel <= T_REL_FRACTION * cv.t_rel
            ),
            f"r_rel below zero motion's ({zero.r_rel:.2f})": model.r_rel < zero.r_rel,
            f"r_rel below constant velocity's ({cv.r_rel:.2f})": model.r_rel < cv.r_rel,
        }
    ok = all(checks.values())
    for what, passed in checks.items():
        print(f"  {'pass' if passed else 'FAIL'}: {what}")
    if not a.generalisation:
        print(
            "  -> the trained model clears the held-out gate"
            if ok
            else "  -> the trained model does NOT clear the held-out gate"
        )
    if a.json:
        with open(a.json, "w", encoding="utf-8") as f:
            json.dump(
                {
                    "sequence": a.sequence,
                    "frames": n,
                    "scores": {
                        k: {
                            "t_rel": r.t_rel,
                            "r_rel": r.r_rel,
                            "ate": r.ate,
                            "t_rel_scale_aligned": r.t_rel_scale_aligned,
                            "scale_fit": r.scale_fit,
                        }
                        for k, r in scores.items()
                    },  # fmt: skip
                    "checks": checks,
                    "pass": ok,
                },
                f,
                indent=2,
            )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
