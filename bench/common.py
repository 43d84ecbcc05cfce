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

from core.text import table  # noqa: E402, F401  (after the path insert; benches import it from here)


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


def tree_rss(pid: int) -> int:
    """Resident bytes of process ``pid`` and all its descendants now (Linux /proc)."""
    children: dict[int, list[int]] = {}
    rss: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            pages = int((d / "statm").read_text().split()[1])
        except (OSError, ValueError, IndexError):
            continue  # the process ended while we looked
        children.setdefault(ppid, []).append(int(d.name))
        rss[int(d.name)] = pages * os.sysconf("SC_PAGE_SIZE")
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        total += rss.get(p, 0)
        todo += children.get(p, [])
    return total


def median(values: list[float]) -> float:
    return statistics.median(values)


def synthetic_mcap(kitti_root: Path, repeats: int = 1) -> Path:
    """Every sequence of a synthetic KITTI folder, one after the other (``repeats`` times), as
    one MCAP log (foxglove JPEG CompressedImage + PoseInFrame, zstd chunks; cached). Each
    sequence's trajectory continues from where the previous one ended, times run on at 10 Hz."""
    import cv2
    import numpy as np

    from core.trajectory_io import read_kitti_poses
    from ingest.mcap.writer import write_camera_log

    log = OUT / f"{kitti_root.name}_all{'' if repeats == 1 else f'_x{repeats}'}.mcap"
    if not log.exists():
        frames, poses = [], []
        for seq in sorted((kitti_root / "sequences").iterdir()) * repeats:
            paths = sorted((seq / "image_2").glob("*.png"))
            frames += [cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB) for p in paths]
            P = read_kitti_poses(kitti_root / "poses" / f"{seq.name}.txt")
            base = poses[-1] if poses else np.eye(4)
            poses += list(base @ np.linalg.inv(P[0]) @ P)
        t = np.arange(len(frames), dtype=np.int64) * 100_000_000
        tmp = log.with_suffix(".tmp")
        write_camera_log(
            tmp, frames, t, poses=np.stack(poses), encoding="protobuf", image_format="jpeg"
        )
        tmp.rename(log)
    return log
