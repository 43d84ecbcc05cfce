"""Clip reading from the store against a bare pyarrow + OpenCV loop over the same files.

Both read the same clips (T frames each, in the same shuffled order) from the same memory-mapped
Arrow shards and decode every image with OpenCV. The store's reader adds what training needs:
shard lookup, relative poses, augmentation bookkeeping, tensors. Target: >= 90 % of the bare
loop's clips/s. Then peak RSS of a reader process over stores of 1x and 3x the size: it must
not grow with store size (shards are memory-mapped through a small LRU).

    python bench/store.py [--frames 1000] [--rounds 5]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import shutil
import subprocess
import sys
import time

import common
import cv2
import numpy as np
import pyarrow as pa

from core.store import ClipDataset, ClipSampler, ClipSpec, ClipStore
from core.store.format import row_checksums
from core.store.writer import DEFAULT_FRAMES_PER_SHARD as FPS
from ingest.from_kitti import ingest_kitti

T = 5


def clip_order(ds: ClipDataset) -> list[int]:
    return ClipSampler(len(ds), seed=0).indices().tolist()


def run_store(store: ClipStore, order: list[int]) -> tuple[float, int]:
    ds = ClipDataset(store, spec=ClipSpec(clip_length=T, clip_stride=T - 1))
    t0 = time.perf_counter()
    nbytes = 0
    for i in order:
        item = ds[i]
        nbytes += item["frames"].numel()
    return time.perf_counter() - t0, nbytes


def run_bare(store_dir, ds: ClipDataset, order: list[int]) -> float:
    """Memory-map every shard with plain pyarrow, decode each clip's images with OpenCV."""
    manifest = json.loads((store_dir / "manifest.json").read_text())
    shards = {}
    for s in manifest["shards"]:
        batch = pa.ipc.open_file(pa.memory_map(str(store_dir / s["path"]))).get_batch(0)
        shards.setdefault(s["sequence"], []).append((s["first_frame"], batch))
    t0 = time.perf_counter()
    for i in order:
        name, start = ds._starts[i]
        frames = []
        for pos in range(start, start + T):
            first, batch = shards[name][pos // FPS]  # ingest cut shards of FPS frames
            buf = batch.column(3)[pos - first].as_buffer()
            img = cv2.imdecode(np.frombuffer(buf, np.uint8), cv2.IMREAD_COLOR)
            frames.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
        np.stack(frames)
    return time.perf_counter() - t0


def peak_rss_child(store_dir: str, sequences: list[str]) -> None:
    store = ClipStore.open(store_dir)
    ds = ClipDataset(store, sequences, ClipSpec(clip_length=T, clip_stride=T - 1))
    for i in clip_order(ds):
        ds[i]
    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--frames", type=int, default=700, help="frames per sequence (3 sequences)")
    p.add_argument("--size", default="640x192")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--rss-child", nargs="+", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.rss_child:
        return peak_rss_child(args.rss_child[0], args.rss_child[1:])
    w, h = (int(v) for v in args.size.split("x"))
    src = common.synthetic_kitti(args.frames, 3, w, h)
    store_dir = common.OUT / f"store_{src.name}"
    stale = (store_dir / "manifest.json").exists() and ClipStore.open(store_dir).manifest.shards[
        0
    ].rows_crc32 is None  # cached before the row checksums: re-ingest
    if stale:
        shutil.rmtree(store_dir)
    if not (store_dir / "manifest.json").exists():
        ingest_kitti(src, store_dir, progress=False)
    store = ClipStore.open(store_dir)
    ds = ClipDataset(store, spec=ClipSpec(clip_length=T, clip_stride=T - 1))
    order = clip_order(ds)
    encoded = sum(s.num_bytes for s in store.manifest.shards)
    frames_read = len(order) * T
    mean_frame_bytes = encoded / sum(store.num_frames(n) for n in store.sequences)
    store_t, bare_t, nocheck_t = [], [], []

    def unchecked() -> ClipStore:  # the same store read without the row checksums
        opened = ClipStore.open(store_dir)
        m = dataclasses.replace(
            opened.manifest,
            shards=[dataclasses.replace(sh, rows_crc32=None) for sh in opened.manifest.shards],
        )
        return ClipStore(opened.uri, m)

    for r in range(args.rounds):  # alternate, so drifting machine load hits both alike
        store_t.append(run_store(ClipStore.open(store_dir), order)[0])
        bare_t.append(run_bare(store_dir, ds, order))
        nocheck_t.append(run_store(unchecked(), order)[0])
        print(
            f"round {r}: store {len(order) / store_t[-1]:.1f} clips/s, bare {len(order) / bare_t[-1]:.1f} clips/s, store without row checks {len(order) / nocheck_t[-1]:.1f}",
            flush=True,
        )
    s, b = common.median(store_t), common.median(bare_t)
    nc = common.median(nocheck_t)
    mb = frames_read * mean_frame_bytes / 1e6
    print()
    print(
        f"{len(order)} clips of {T} frames ({w}x{h} PNG), store of {3 * args.frames} frames, {encoded / 1e6:.0f} MB; medians of {args.rounds} rounds"
    )
    print(common.table([
        ["reader", "clips/s", "MB/s (encoded)", "ratio"],
        ["bare pyarrow mmap + cv2", f"{len(order) / b:.1f}", f"{mb / b:.1f}", "1.00"],
        ["ClipDataset (store)", f"{len(order) / s:.1f}", f"{mb / s:.1f}", f"{b / s:.2f}"],
        ["  the same, row checksums off", f"{len(order) / nc:.1f}", f"{mb / nc:.1f}",
         f"{b / nc:.2f}"],
    ]))  # fmt: skip
    # What the reader's row checksums (shard metadata against the manifest's CRC-32s, once per
    # shard opened) cost inside the store side's time above.
    batches = [store._read_shard(sh) for sh in store.manifest.shards]
    t0 = time.perf_counter()
    for batch in batches:
        row_checksums(batch)
    crc_s = time.perf_counter() - t0
    opens = len(store.manifest.shards)  # at least once each per pass (LRU of 16: more)
    print(f"\nrow checksums: {crc_s / opens * 1e3:.3f} ms per shard of {FPS} frames; "
          f"{opens} shards = {crc_s / s:.2%} of the store side's time per pass")  # fmt: skip
    rss = {}
    for label, seqs in (("1 sequence", ["00"]), ("3 sequences", ["00", "01", "02"])):
        out = subprocess.run(
            [sys.executable, __file__, "--rss-child", str(store_dir), *seqs],
            check=True, capture_output=True, text=True,
        )  # fmt: skip
        rss[label] = float(out.stdout.strip().splitlines()[-1])
    print()
    print(common.table([["reading", "peak RSS (MiB)"]] + [[k, f"{v:.0f}"] for k, v in rss.items()]))
    growth = rss["3 sequences"] / rss["1 sequence"]
    print(f"peak RSS ratio 3x store / 1x store: {growth:.2f}")
    print(f"bench: store_row_checks ratio={nc / s:.3f} target=0.98 "
          f"{'pass' if nc / s >= 0.98 else 'FAIL'}")  # fmt: skip
    print(f"bench: store_read ratio={b / s:.2f} target=0.90 {'pass' if b / s >= 0.9 else 'FAIL'}")
    print(
        f"bench: store_rss_3x ratio={growth:.2f} target=1.10 {'pass' if growth <= 1.1 else 'FAIL'}"
    )


if __name__ == "__main__":
    main()
