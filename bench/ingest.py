"""``ingest kitti`` frames/s against a bare read + decode (+ encode) loop over the same files.

Two cases, each measured alternately with its own baseline in the same run (medians):

- png passthrough (the default): ingest reads each PNG, decodes it once to prove it is readable
  and stores the original bytes. Baseline: read the file + cv2.imdecode.
- jpeg re-encode: ingest reads, decodes and re-encodes as JPEG. Baseline: read + imdecode +
  imencode(.jpg).

Target: ingest >= 85 % of its baseline. ``python bench/ingest.py [--frames 500] [--rounds 5]``
"""

from __future__ import annotations

import argparse
import shutil
import time

import common
import cv2
import numpy as np

from ingest.from_kitti import ingest_kitti


def bare(paths, encode: bool) -> float:
    t0 = time.perf_counter()
    for p in paths:
        data = np.fromfile(p, dtype=np.uint8)
        bgr = cv2.imdecode(data, cv2.IMREAD_COLOR)
        if encode:
            cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 95])
    return time.perf_counter() - t0


def run_ingest(src, encoding: str) -> float:
    out = common.OUT / "ingest_bench_store"
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    ingest_kitti(src, out, encoding=encoding, progress=False)
    return time.perf_counter() - t0


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--frames", type=int, default=700, help="frames per sequence (3 sequences)")
    p.add_argument("--size", default="640x192")
    p.add_argument("--rounds", type=int, default=5)
    args = p.parse_args()
    w, h = (int(v) for v in args.size.split("x"))
    src = common.synthetic_kitti(args.frames, 3, w, h)
    paths = sorted(src.glob("sequences/*/image_2/*.png"))
    n = len(paths)
    rows = [["case", "bare frames/s", "ingest frames/s", "ratio"]]
    for encoding, encode in (("png", False), ("jpeg", True)):
        ing, base = [], []
        for r in range(args.rounds):
            base.append(bare(paths, encode))
            ing.append(run_ingest(src, encoding))
            print(
                f"{encoding} round {r}: bare {n / base[-1]:.0f}/s, ingest {n / ing[-1]:.0f}/s",
                flush=True,
            )
        b, i = common.median(base), common.median(ing)
        rows.append(
            [
                f"{encoding} ({'re-encode' if encode else 'passthrough'})",
                f"{n / b:.0f}",
                f"{n / i:.0f}",
                f"{b / i:.2f}",
            ]
        )
    print()
    print(f"{n} frames {w}x{h}, one process; medians of {args.rounds} rounds")
    print(common.table(rows))


if __name__ == "__main__":
    main()
