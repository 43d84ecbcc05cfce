"""The KITTI odometry metric (``core.metrics``) against a per-segment Python loop of the devkit.

Both sides score the same estimate against real KITTI ground truth (sequences 00..10 from
``../shared/data/kitti_poses`` beside the checkout, ``common.SHARED_DATA``, the folder the tests
read; skipped with a message when it is missing). The
estimate is the ground truth with seeded noise composed into every relative pose (a rotation of
~0.002 rad per axis, a translation of ~2 % of the step), recomposed from the first frame.

* **reference**: the devkit's ``calcSequenceErrors`` written out in Python, one segment at a
  time: path lengths accumulated frame by frame, first frames every ``STEP`` = 10th frame, for
  each length L the end frame found by scanning forward from the first frame for the first
  ``d > d_first + L``, then ``E = inv(inv(P_f) P_l) @ (inv(G_f) G_l)`` with general 4x4
  inverses, and t_rel / r_rel the means over all segments;
* **library**: ``core.metrics.kitti_metrics(gt, est, "none")``, the public call (it also
  re-bases, computes ATE and the by-length / by-speed tables: more work than the reference).

Values must be identical (t_rel, r_rel within 1e-9 relative, the same segments, also checked
against ``kitti_segments`` row by row); the figure is reference time / library time over the
whole sequence set, medians of alternating rounds (target >= 20).

    python bench/metrics.py [--rounds 5] [--ref-rounds 5] [--sequences 00 01 ...]
"""

from __future__ import annotations

import argparse
import math
import time

import common  # noqa: F401  (puts the project on sys.path)
import numpy as np
from common import SHARED_DATA, median, save_summary, table

from core.geometry import compose, pose6_to_matrix, relative_poses
from core.metrics import FRAME_PERIOD_S, LENGTHS, STEP, kitti_metrics, kitti_segments
from core.trajectory_io import read_kitti_poses

POSES = SHARED_DATA / "kitti_poses"
DEFAULT_SEQUENCES = [f"{i:02d}" for i in range(11)]
TARGET = 20.0
RTOL = 1e-9
ROT_NOISE = 0.002  # rad, per axis
TRANS_NOISE = 0.02  # of the step's length, per axis


def noisy_estimate(gt: np.ndarray, seed: int) -> np.ndarray:
    """The ground truth with seeded noise composed into each relative pose (deterministic)."""
    rel = relative_poses(gt)
    rng = np.random.default_rng(seed)
    step = np.linalg.norm(rel[:, :3, 3], axis=1, keepdims=True)
    noise = np.concatenate(
        [
            TRANS_NOISE * step * rng.standard_normal((len(rel), 3)),
            ROT_NOISE * rng.standard_normal((len(rel), 3)),
        ],
        axis=1,
    )
    return compose(rel @ pose6_to_matrix(noise), start=gt[0])


# --------------------------------------------------------------------------------------------------
# Reference: the devkit (evaluate_odometry.cpp), one segment at a time


def ref_distances(poses: np.ndarray) -> list[float]:
    """trajectoryDistances: cumulative ground-truth path length, frame by frame."""
    dist = [0.0]
    for i in range(1, len(poses)):
        dx, dy, dz = (poses[i, :3, 3] - poses[i - 1, :3, 3]).tolist()
        dist.append(dist[-1] + math.sqrt(dx * dx + dy * dy + dz * dz))
    return dist


def ref_last_frame(dist: list[float], first: int, length: float) -> int:
    """lastFrameFromSegmentLength: the first frame with d > d_first + length, else -1."""
    for i in range(first, len(dist)):
        if dist[i] > dist[first] + length:
            return i
    return -1


def ref_segments(gt: np.ndarray, est: np.ndarray) -> list[tuple[int, float, float, float, float]]:
    """calcSequenceErrors: (first, length, t_err / L, r_err / L, speed) per segment."""
    dist = ref_distances(gt)
    out = []
    for first in range(0, len(gt), STEP):
        for length in LENGTHS:
            last = ref_last_frame(dist, first, length)
            if last == -1:
                continue
            d_gt = np.linalg.inv(gt[first]) @ gt[last]
            d_est = np.linalg.inv(est[first]) @ est[last]
            E = np.linalg.inv(d_est) @ d_gt
            a, b, c = E[0, 0], E[1, 1], E[2, 2]
            d = 0.5 * (a + b + c - 1.0)
            r_err = math.acos(max(min(d, 1.0), -1.0))
            t_err = math.sqrt(E[0, 3] ** 2 + E[1, 3] ** 2 + E[2, 3] ** 2)
            speed = length / (FRAME_PERIOD_S * (last - first + 1))
            out.append((first, length, t_err / length, r_err / length, speed))
    return out


def reference(gt: np.ndarray, est: np.ndarray) -> tuple[float, float, int, list]:
    """(t_rel %, r_rel deg / 100 m, segments, the segment rows)."""
    seg = ref_segments(gt, est)
    if not seg:
        return float("nan"), float("nan"), 0, seg
    t_rel = sum(s[2] for s in seg) / len(seg) * 100
    r_rel = sum(s[3] for s in seg) / len(seg) * 180 / math.pi * 100
    return t_rel, r_rel, len(seg), seg


def library(gt: np.ndarray, est: np.ndarray) -> tuple[float, float, int]:
    r = kitti_metrics(gt, est, "none")
    return r.t_rel, r.r_rel, r.segments


# --------------------------------------------------------------------------------------------------


def _close(a: float, b: float) -> bool:
    return math.isclose(a, b, rel_tol=RTOL, abs_tol=0.0) or (math.isnan(a) and math.isnan(b))


def check(name: str, gt: np.ndarray, est: np.ndarray) -> list[str]:
    """What differs between the reference and the library on one sequence (empty: identical)."""
    t_ref, r_ref, n_ref, rows = reference(gt, est)
    t_lib, r_lib, n_lib = library(gt, est)
    problems = []
    if n_ref != n_lib:
        problems.append(f"{name}: {n_ref} reference segments, {n_lib} library segments")
    if not _close(t_ref, t_lib):
        problems.append(f"{name}: t_rel reference {t_ref!r} library {t_lib!r}")
    if not _close(r_ref, r_lib):
        problems.append(f"{name}: r_rel reference {r_ref!r} library {r_lib!r}")
    seg = kitti_segments(gt, est)  # without kitti_metrics' re-basing: row by row
    ref = np.asarray(rows, dtype=np.float64).reshape(-1, 5)
    lib = np.stack([seg.first, seg.length, seg.t_err, seg.r_err, seg.speed], axis=1)
    if ref.shape != lib.shape or not np.array_equal(ref[:, :2], lib[:, :2]):
        problems.append(f"{name}: kitti_segments has other segments than the reference")
    elif not np.allclose(ref[:, 2:], lib[:, 2:], rtol=RTOL, atol=0.0):
        worst = np.abs(ref[:, 2:] - lib[:, 2:]) / np.maximum(np.abs(ref[:, 2:]), 1e-300)
        problems.append(f"{name}: kitti_segments rows differ by up to {worst.max():.3g} relative")
    return problems


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--rounds", type=int, default=5, help="rounds of the library")
    p.add_argument("--ref-rounds", type=int, default=5, help="of those, rounds of the reference")
    p.add_argument("--sequences", nargs="+", default=DEFAULT_SEQUENCES)
    args = p.parse_args()
    ref_rounds = max(1, min(args.ref_rounds, args.rounds))
    if not POSES.is_dir():
        print(
            f"bench: metrics skipped: no KITTI ground truth at {POSES} (NN.txt pose files; the "
            "project's shared data, ../shared/data beside the checkout)"
        )
        return
    data = {}
    for name in args.sequences:
        path = POSES / f"{name}.txt"
        if not path.is_file():
            print(f"  {path} missing: sequence {name} left out")
            continue
        gt = read_kitti_poses(path)
        data[name] = (gt, noisy_estimate(gt, seed=int(name)))
    if not data:
        print(f"bench: metrics skipped: none of the sequences {args.sequences} in {POSES}")
        return
    print(f"{len(data)} sequences, {sum(len(g) for g, _ in data.values())} frames; checking values")
    problems = [msg for name, (gt, est) in data.items() for msg in check(name, gt, est)]
    for msg in problems:
        print(f"  DIFFERS {msg}")
    counts = {name: library(gt, est) for name, (gt, est) in data.items()}

    ref_t: dict[str, list[float]] = {n: [] for n in data}
    lib_t: dict[str, list[float]] = {n: [] for n in data}
    ref_total, lib_total = [], []
    for r in range(args.rounds):  # alternate, so drifting machine load hits both alike
        if r < ref_rounds:
            for name, (gt, est) in data.items():
                t0 = time.perf_counter()
                reference(gt, est)
                ref_t[name].append(time.perf_counter() - t0)
            ref_total.append(sum(v[-1] for v in ref_t.values()))
        for name, (gt, est) in data.items():
            t0 = time.perf_counter()
            library(gt, est)
            lib_t[name].append(time.perf_counter() - t0)
        lib_total.append(sum(v[-1] for v in lib_t.values()))
        ref_msg = f"reference {ref_total[-1] * 1e3:.0f} ms, " if r < ref_rounds else ""
        print(f"round {r + 1}/{args.rounds}: {ref_msg}library {lib_total[-1] * 1e3:.1f} ms")

    rows = [["sequence", "frames", "segments", "t_rel %", "r_rel deg/100m", "reference ms"]]
    rows[0] += ["library ms", "ratio"]
    for name, (gt, _) in data.items():
        t_rel, r_rel, n = counts[name]
        ref, lib = median(ref_t[name]), median(lib_t[name])
        rows.append([name, str(len(gt)), str(n), f"{t_rel:.3f}", f"{r_rel:.4f}"])
        rows[-1] += [f"{ref * 1e3:.1f}", f"{lib * 1e3:.2f}", f"{ref / lib:.1f}"]
    ref, lib = median(ref_total), median(lib_total)
    ratio = ref / lib
    n_frames = sum(len(g) for g, _ in data.values())
    n_seg = sum(c[2] for c in counts.values())
    rows.append(["all", str(n_frames), str(n_seg), "", "", f"{ref * 1e3:.1f}", f"{lib * 1e3:.2f}"])
    rows[-1].append(f"{ratio:.1f}")
    print()
    print(
        f"medians of {ref_rounds} reference / {args.rounds} library rounds; library = "
        "kitti_metrics(gt, est, 'none')"
    )
    print(table(rows))
    per_seq = median([median(ref_t[n]) / median(lib_t[n]) for n in data])
    print(f"median per-sequence ratio {per_seq:.1f}; overall (whole set) ratio {ratio:.1f}")
    identical = not problems
    print("values identical" if identical else f"values DIFFER on {len(problems)} check(s) above")
    ok = identical and ratio >= TARGET
    line = f"bench: metrics ratio={ratio:.1f} target={TARGET:g} {'pass' if ok else 'FAIL'}"
    whole = args.sequences == DEFAULT_SEQUENCES and len(data) == len(DEFAULT_SEQUENCES)
    save_summary("metrics" if whole else "metrics_partial", [line])


if __name__ == "__main__":
    main()
