"""Rendering cost of the randomised world families against the original (classic) world.

Per family, the same seeds' 160-frame drives at 320x96, every frame as ``ingest synth`` writes it
(for the train and held-out families: traffic, tunnel, shadows, motion blur, the JPEG round trip
of the KITTI layout). Families alternate within each round, so machine load hits them alike.
Reported: median ms per frame over all frames, and its ratio to classic (target <= 1.5).

    python bench/synth_worlds.py [--rounds 2] [--seeds 0 1 2] [--frames 160]
"""

from __future__ import annotations

import argparse
import time

import common  # noqa: F401  (puts the project on sys.path)
import numpy as np

from ingest.synth.generate import _setup

WORLDS = ("classic", "train", "heldout")


def frame_times(world: str, seed: int, frames: int) -> list[float]:
    shot = _setup(frames, 320, 96, seed, None, 0, 1, world)
    out = []
    for i in range(frames):
        t = time.perf_counter()
        shot.frame(i)
        out.append(time.perf_counter() - t)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--frames", type=int, default=160)
    a = p.parse_args()
    times: dict[str, list[float]] = {w: [] for w in WORLDS}
    for r in range(a.rounds):
        for seed in a.seeds:
            order = WORLDS if (r + seed) % 2 == 0 else WORLDS[::-1]
            for w in order:
                times[w] += frame_times(w, seed, a.frames)
    base = np.median(times["classic"]) * 1e3
    for w in WORLDS:
        ms = np.median(times[w]) * 1e3
        print(f"{w:8s} {ms:6.1f} ms/frame (median of {len(times[w])}), x{ms / base:.2f} classic")
    worst = max(np.median(times[w]) * 1e3 for w in WORLDS[1:]) / base
    line = f"bench: synth_world_cost ratio={worst:.2f} target=1.50 {'pass' if worst <= 1.5 else 'FAIL'}"
    common.save_summary("synth_worlds", [line])


if __name__ == "__main__":
    main()
