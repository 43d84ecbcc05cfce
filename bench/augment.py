"""What the image augmentations (core.store.augment_image) cost a training clip.

The clips the long recipe cuts (5 frames of 320x96, in the model's camera, from the frame
cache as the trainer reads them: no decoding in the loop) are cut with every augmentation off
(the baseline), with each one alone at the strength of its docs/training.md lever, and with
all of them. The settings alternate within each round, so machine load hits them alike.
Reported: the median us per clip of each, beside the long recipe's own training step per clip
(its network, batch and precision, ``bench/train.py``'s bare step, timed in the same run): the
ratio is that step's time over the step's plus the augmentations' (all on). Target >= 0.8:
augmenting costs at most a quarter of what training a clip costs, with nothing overlapping
them (the recipe cuts clips in the training process).

    python bench/augment.py [--rounds 5] [--clips 400]
"""

from __future__ import annotations

import argparse
import time

import common
import numpy as np
import torch
from train import bare_step

from core.camera import Pinhole
from core.store import ClipDataset, ClipSpec, ClipStore
from ingest.from_kitti import ingest_kitti
from trainer.config import load_config
from trainer.precision import resolve

LEVERS = {  # docs/training.md, "Learning motion, not looks": the strengths the levers use
    "downscale_max": 0.5,
    "crop_max": 0.25,
    "blur_max": 1.0,
    "gain_range": 0.3,
    "gamma_range": 0.25,
    "colour_range": 0.1,
    "frame_gain_range": 0.08,
    "noise_max": 3.0,
}


def per_clip(ds: ClipDataset, n: int) -> float:
    t = time.perf_counter()
    for i in range(n):
        ds[i % len(ds)]
    return (time.perf_counter() - t) / n


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--clips", type=int, default=400)
    a = p.parse_args()
    src = common.synthetic_kitti(120, 2, 320, 96)
    store_dir = common.OUT / "augment_store"
    if not (store_dir / "manifest.json").exists():
        ingest_kitti(src, store_dir, progress=False)
    store = ClipStore.open(store_dir)
    cam = Pinhole.kitti(320, 96)
    settings = {"off": {}, **{k: {k: v} for k, v in LEVERS.items()}, "all": dict(LEVERS)}
    sets = {}
    for name, table in settings.items():
        spec = ClipSpec(clip_length=5, clip_stride=4, max_skip=3, hflip_prob=0.5, camera=cam,
                        augment=table)  # fmt: skip
        ds = ClipDataset(store, spec=spec, seed=0, cache_bytes=1 << 30)
        ds.warm_cache()
        per_clip(ds, 20)
        sets[name] = ds
    times: dict[str, list[float]] = {k: [] for k in sets}
    for _ in range(a.rounds):
        for name, ds in sets.items():
            times[name].append(per_clip(ds, a.clips))
    cfg = load_config(common.ROOT / "configs" / "cpu-long.toml")
    torch.set_num_threads(cfg.runtime.threads)
    precision, _ = resolve(cfg.runtime.precision, torch.device("cpu"))
    step = [bare_step(cfg, precision, steps=6)["step_s"] / cfg.optim.batch_size for _ in range(3)]
    med = {k: float(np.median(v)) for k, v in times.items()}
    rows = [[k, f"{med[k] * 1e6:.0f}", f"{(med[k] - med['off']) * 1e6:+.0f}"] for k in med]
    rows.append([f"training step ({precision}), a clip", f"{np.median(step) * 1e6:.0f}", ""])
    print(common.table([["setting", "us / clip", "added us / clip"], *rows]))
    s = float(np.median(step))
    ratio = s / (s + med["all"] - med["off"])
    line = f"bench: augment_all ratio={ratio:.2f} target=0.8 {'pass' if ratio >= 0.8 else 'FAIL'}"
    common.save_summary("augment", [line])


if __name__ == "__main__":
    main()
