"""Clip reading from the store against a bare pyarrow + OpenCV loop over the same files.

Both read the same clips (T frames each, in the same shuffled order) from the same memory-mapped
Arrow shards and decode every image with OpenCV; each pass runs in a fresh process. The bare
loop runs twice: stacking the decoded frames (what a plain loop does), and converting each into
its slot of the clip's array (what the store does); the store is gated against the faster. The store's reader adds what training needs:
shard lookup, relative poses, augmentation bookkeeping, tensors. Target: >= 90 % of the bare
loop's clips/s. Then peak RSS of a reader process over stores of 1x and 3x the size: it must
not grow with store size (shards are memory-mapped through a small LRU).

Then the same store on object storage: a real S3 server (moto's, on 127.0.0.1) behind a
byte-counting TCP proxy, read as ``s3://`` through ``AWS_ENDPOINT_URL`` the way a user points
at MinIO or S3. Per epoch: bytes that crossed the wire (HTTP included) against the encoded
image bytes of the frames the epoch's clips read. Target: at most 1.2x (range reads of one
frame each, one footer per shard; the index sidecars instead of whole shards for the poses).

    python bench/store.py [--frames 1000] [--rounds 5] [--no-s3]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import common
import cv2
import numpy as np
import pyarrow as pa

from core.store import ClipDataset, ClipSampler, ClipSpec, ClipStore
from core.store.format import row_checksums
from core.store.remote import ShardCache, fetch_stats, reset_fetch_stats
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


def run_bare(store_dir, ds: ClipDataset, order: list[int], into: bool = False) -> float:
    """Memory-map every shard with plain pyarrow, decode each clip's images with OpenCV and
    stack them; ``into``: convert each straight into its slot of the clip's array instead (as
    the store does), which saves a copy of the clip and a fresh allocation."""
    t0 = time.perf_counter()  # from a closed store, as the store side starts
    manifest = json.loads((store_dir / "manifest.json").read_text())
    shards = {}
    for s in manifest["shards"]:
        reader = pa.ipc.open_file(pa.memory_map(str(store_dir / s["path"])))
        shards.setdefault(s["sequence"], []).append((s["first_frame"], reader))
    for i in order:
        name, start = ds._starts[i]
        frames, out = [], None
        for k, pos in enumerate(range(start, start + T)):
            first, reader = shards[name][pos // FPS]  # ingest cut shards of FPS frames
            buf = reader.get_batch(pos - first).column(3)[0].as_buffer()  # a batch a frame
            img = cv2.imdecode(np.frombuffer(buf, np.uint8), cv2.IMREAD_COLOR)
            if into:
                if out is None:
                    out = np.empty((T, *img.shape), np.uint8)
                cv2.cvtColor(img, cv2.COLOR_BGR2RGB, dst=out[k])
            else:
                frames.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
        if not into:
            np.stack(frames)
    return time.perf_counter() - t0


def unchecked(store_dir) -> ClipStore:
    """The store read without the row checksums."""
    opened = ClipStore.open(store_dir)
    m = dataclasses.replace(
        opened.manifest,
        shards=[dataclasses.replace(sh, rows_crc32=None) for sh in opened.manifest.shards],
    )
    return ClipStore(opened.uri, m)


def time_child(kind: str, store_dir: str) -> None:
    """One timed pass of one reader (store, bare or nocheck): prints its seconds."""
    store_dir = Path(store_dir)
    ds = ClipDataset(ClipStore.open(store_dir), spec=ClipSpec(clip_length=T, clip_stride=T - 1))
    order = clip_order(ds)
    # Warm up, untimed, through another reader: the libraries' lazy imports and first-call
    # setup (pyarrow loads pandas and its compute registry on first use, ~0.4 s) are paid once
    # per process, not per epoch. The timed pass still starts from a closed store.
    ds[order[0]]
    run_bare(store_dir, ds, order[:1])
    if kind in ("bare", "bare-into"):
        print(run_bare(store_dir, ds, order, into=kind == "bare-into"))
    else:
        opened = ClipStore.open(store_dir) if kind == "store" else unchecked(store_dir)
        print(run_store(opened, order)[0])


def peak_rss_child(store_dir: str, sequences: list[str]) -> None:
    store = ClipStore.open(store_dir)
    ds = ClipDataset(store, sequences, ClipSpec(clip_length=T, clip_stride=T - 1))
    for i in clip_order(ds):
        ds[i]
    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)


class CountingProxy:
    """A TCP forwarder on 127.0.0.1 that counts the bytes it passes each way."""

    def __init__(self, target: tuple[str, int]):
        self.target = target
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.down = self.up = 0
        self.lock = threading.Lock()
        threading.Thread(target=self._accept, daemon=True).start()

    def reset(self) -> None:
        with self.lock:
            self.down = self.up = 0

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self.sock.accept()
            except OSError:
                return
            server = socket.create_connection(self.target)
            threading.Thread(target=self._pump, args=(client, server, "up"), daemon=True).start()
            threading.Thread(target=self._pump, args=(server, client, "down"), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket, way: str) -> None:
        try:
            while data := src.recv(1 << 16):
                with self.lock:
                    setattr(self, way, getattr(self, way) + len(data))
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass


def s3_epochs(store_dir, local: ClipStore) -> list[tuple[str, float]]:
    """The store uploaded to a local S3 server; epochs read through the counting proxy."""
    import boto3
    import pyarrow.fs as pafs
    from moto.server import ThreadedMotoServer

    from core.store.location import filesystem_from_uri

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    proxy = CountingProxy(("127.0.0.1", port))
    os.environ.update(
        AWS_ENDPOINT_URL=f"http://127.0.0.1:{proxy.port}",
        AWS_ACCESS_KEY_ID="bench",
        AWS_SECRET_ACCESS_KEY="bench",
        AWS_DEFAULT_REGION="us-east-1",
    )
    image_bytes = {}  # (sequence, position) -> encoded image bytes, from the local copy
    rows = []
    try:
        boto3.client("s3", endpoint_url=f"http://127.0.0.1:{port}").create_bucket(Bucket="bench")
        s3, _ = filesystem_from_uri("s3://bench/store")
        pafs.copy_files(str(store_dir), "bench/store", destination_filesystem=s3)
        encoded = sum(s.num_bytes for s in local.manifest.shards)
        cache_root = Path(tempfile.mkdtemp(prefix="bench-cache-"))
        cases = [  # label, rank, world, epochs, cache bound (None: no bound), fresh cache
            ("1 rank, epoch 0 (cold cache)", 0, 1, [0], None, True),
            ("1 rank, epoch 1 (cache kept)", 0, 1, [1], None, False),
            ("rank 0 of 2, epoch 0 (cold)", 0, 2, [0], None, True),
            ("1 rank, cache bound 25 % of store, epochs 0-1", 0, 1, [0, 1], encoded // 4, True),
        ]
        for label, rank, world, epochs, bound, fresh in cases:
            if fresh:
                shutil.rmtree(cache_root, ignore_errors=True)
            cache = ShardCache(cache_root, bound if bound is not None else 1 << 40)
            proxy.reset()
            reset_fetch_stats()
            store = ClipStore.open("s3://bench/store", cache=cache)
            ds = ClipDataset(store, spec=ClipSpec(clip_length=T, clip_stride=T - 1))
            needed = per_clip = 0  # distinct frames of each epoch; every clip's frames
            for e in epochs:
                seen = []
                sampler = ClipSampler(len(ds), rank, world, seed=0)
                sampler.set_epoch(e)
                for i in sampler:
                    item = ds[i]
                    seen += [(item["sequence"], pos) for pos in item["positions"].tolist()]
                for key in seen:
                    if key not in image_bytes:
                        image_bytes[key] = local.record(*key).image.size
                needed += sum(image_bytes[k] for k in set(seen))
                per_clip += sum(image_bytes[k] for k in seen)
            stats = fetch_stats()
            wire = proxy.down + proxy.up
            rows.append(
                (label, needed, per_clip, stats["fetched_bytes"], wire, stats["requests"], bound)
            )
    finally:
        server.stop()
    return rows, encoded


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--frames", type=int, default=700, help="frames per sequence (3 sequences)")
    p.add_argument("--size", default="640x192")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--no-s3", action="store_true", help="skip the object-storage part")
    p.add_argument("--rss-child", nargs="+", help=argparse.SUPPRESS)
    p.add_argument("--time-child", nargs=2, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.time_child:
        return time_child(*args.time_child)
    if args.rss_child:
        return peak_rss_child(args.rss_child[0], args.rss_child[1:])
    w, h = (int(v) for v in args.size.split("x"))
    src = common.synthetic_kitti(args.frames, 3, w, h)
    store_dir = common.OUT / f"store_{src.name}"
    stale = (store_dir / "manifest.json").exists() and ClipStore.open(store_dir).manifest.shards[
        0
    ].rows_per_batch is None  # cached in format version 1: re-ingest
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

    # Each pass in a fresh process, the readers alternating (so drifting machine load hits
    # them alike): within one process the allocator's state left by one reader (glibc's mmap
    # threshold moves with what was freed) changed the next one's rate by up to 20 %.
    readers = ["store", "bare", "nocheck", "bare-into"]
    times = {k: [] for k in readers}
    for r in range(args.rounds):
        for kind in readers[r % 4 :] + readers[: r % 4]:
            out = subprocess.run(
                [sys.executable, __file__, "--time-child", kind, str(store_dir)],
                check=True, capture_output=True, text=True,
            )  # fmt: skip
            times[kind].append(float(out.stdout.strip().splitlines()[-1]))
        print(f"round {r}: " + ", ".join(f"{k} {len(order) / v[-1]:.1f} clips/s"
                                          for k, v in times.items()), flush=True)  # fmt: skip
    s, b = common.median(times["store"]), common.median(times["bare"])
    nc, bi = common.median(times["nocheck"]), common.median(times["bare-into"])
    mb = frames_read * mean_frame_bytes / 1e6
    print()
    print(
        f"{len(order)} clips of {T} frames ({w}x{h} PNG), store of {3 * args.frames} frames, {encoded / 1e6:.0f} MB; medians of {args.rounds} rounds"
    )
    print(common.table([
        ["reader", "clips/s", "MB/s (encoded)", "ratio"],
        ["bare pyarrow mmap + cv2, np.stack", f"{len(order) / b:.1f}", f"{mb / b:.1f}", "1.00"],
        ["  the same, decoded into the clip's array", f"{len(order) / bi:.1f}",
         f"{mb / bi:.1f}", f"{b / bi:.2f}"],
        ["ClipDataset (store)", f"{len(order) / s:.1f}", f"{mb / s:.1f}", f"{b / s:.2f}"],
        ["  the same, row checksums off", f"{len(order) / nc:.1f}", f"{mb / nc:.1f}",
         f"{b / nc:.2f}"],
    ]))  # fmt: skip
    # Gated against the faster bare loop: the store's own overhead, whichever way a plain loop
    # is written. Round by round (the four passes of a round run back to back, so the machine's
    # drift, which moved one reader's rate by ±10 % between rounds, hits them alike), then the
    # median of the rounds' ratios; the ratio of the medians, from different rounds, is shown
    # beside it.
    paired = [min(tb, tbi) / ts for ts, tb, tbi in
              zip(times["store"], times["bare"], times["bare-into"], strict=True)]  # fmt: skip
    read_ratio = common.median(paired)
    print("store against the faster bare loop, round by round: "
          + " ".join(f"{r:.2f}" for r in paired)
          + f"; median {read_ratio:.2f} (ratio of the medians: {min(b, bi) / s:.2f})")  # fmt: skip
    # What the reader's row checksums (shard metadata against the manifest's CRC-32s, once per
    # shard opened) cost inside the store side's time above.
    batches = []
    for sh in store.manifest.shards:
        reader = pa.ipc.open_file(pa.memory_map(str(store_dir / sh.path)))
        batches.append(reader.read_all().combine_chunks().to_batches()[0])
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
    # The row checks' share of the store side's time, measured directly: the "checksums off"
    # row above differs from the store by less than the rounds' noise (a few %).
    checks = 1 - crc_s / s
    summary = [
        f"bench: store_row_checks ratio={checks:.3f} target=0.98 "
        f"{'pass' if checks >= 0.98 else 'FAIL'}",
        f"bench: store_read ratio={read_ratio:.2f} target=0.90 "
        f"{'pass' if read_ratio >= 0.9 else 'FAIL'}",
        f"bench: store_rss_3x ratio={growth:.2f} target=1.10 {'pass' if growth <= 1.1 else 'FAIL'}",
    ]
    if args.no_s3:
        common.save_summary("store_no_s3", summary)
        return
    rows, encoded = s3_epochs(store_dir, store)
    print(f"\nobject storage (moto S3 server on 127.0.0.1 via a counting proxy), store "
          f"{encoded / 1e6:.1f} MB:")  # fmt: skip
    table = [["epoch(s) read", "needed MB (frames)", "(clip by clip)", "fetched MB",
              "on the wire MB", "requests", "wire / frames", "wire / clips"]]  # fmt: skip
    for label, needed, per_clip, fetched, wire, requests, _ in rows:
        table.append([label, f"{needed / 1e6:.2f}", f"{per_clip / 1e6:.2f}",
                      f"{fetched / 1e6:.2f}", f"{wire / 1e6:.2f}", str(requests),
                      f"{wire / needed:.3f}", f"{wire / per_clip:.3f}"])  # fmt: skip
    print(common.table(table))
    print(
        "needed: the encoded image bytes of the distinct frames the epoch's clips read, and of "
        "every clip's frames\n(consecutive clips share a frame). A cache that holds the node's "
        "share of an epoch fetches each frame\nonce: gated against the distinct frames. A cache "
        "smaller than that evicts a shared frame before its\nsecond clip: gated against what "
        "the clips read."
    )
    worst = max(r[4] / (r[1] if r[6] is None else r[2]) for r in rows)
    summary.append(
        f"bench: store_s3_fetch ratio={worst:.3f} target=1.20 {'pass' if worst <= 1.2 else 'FAIL'}"
    )
    common.save_summary("store", summary)


if __name__ == "__main__":
    main()
