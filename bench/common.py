"""Shared helpers of the benchmarks: a cached synthetic KITTI folder, medians, tables."""

from __future__ import annotations

import os
import statistics
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
OUT = ROOT / "bench-out"


def synthetic_kitti(frames_per_seq: int, sequences: int, width: int, height: int) -> Path:
    """Render (once; cached under bench-out/) a KITTI-layout folder of synthetic sequences."""
    root = OUT / f"kitti_{sequences}x{frames_per_seq}_{width}x{height}"
    done = root / ".complete"
    if not done.exists():
        print(f"rendering {sequences} x {frames_per_seq} frames at {width}x{height} (cached)")
        jobs = [(root, f"{i:02d}", frames_per_seq, width, height, i) for i in range(sequences)]
        with ProcessPoolExecutor(os.cpu_count()) as pool:
            list(pool.map(_render, jobs))
        done.touch()
    return root


def _render(job) -> None:
    from ingest.synth import generate_sequence

    root, name, n, width, height, seed = job
    generate_sequence(root, name, num_frames=n, width=width, height=height, seed=seed)


def median(values: list[float]) -> float:
    return statistics.median(values)


def table(rows: list[list[str]]) -> str:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def synthetic_mcap(kitti_root: Path) -> Path:
    """Sequence 00 of a synthetic KITTI folder as one MCAP log (foxglove JPEG, zstd; cached)."""
    import cv2
    import numpy as np

    from core.trajectory_io import read_kitti_poses
    from ingest.mcap.writer import write_camera_log

    log = OUT / f"{kitti_root.name}_00.mcap"
    if not log.exists():
        seq = kitti_root / "sequences" / "00"
        paths = sorted((seq / "image_2").glob("*.png"))
        frames = [cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB) for p in paths]
        t = (np.loadtxt(seq / "times.txt") * 1e9).astype(np.int64)
        poses = read_kitti_poses(kitti_root / "poses" / "00.txt")
        tmp = log.with_suffix(".tmp")
        write_camera_log(tmp, frames, t, poses=poses, encoding="protobuf", image_format="jpeg")
        tmp.rename(log)
    return log
