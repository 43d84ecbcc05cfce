"""Ingest throughput against bare loops over the same inputs, and scaling with workers.

For each source (a KITTI folder; one MCAP log of the same frames, JPEG CompressedImage):

- 1 worker vs a bare single-process loop doing the same decode work (read + decode, and for
  re-encoding also encode). Target >= 85 %.
- 2 workers vs 1 worker on this 2-core machine. Target >= 1.7x.

Rounds alternate between the contenders; medians are reported.
``python bench/ingest_speed.py [--frames 700] [--rounds 5]``
"""

from __future__ import annotations

import argparse
import shutil
import time

import common
import cv2
import numpy as np

from ingest.from_kitti import ingest_kitti


def bare_kitti(paths, encode: bool) -> float:
    t0 = time.perf_counter()
    for p in paths:
        bgr = cv2.imdecode(np.fromfile(p, dtype=np.uint8), cv2.IMREAD_COLOR)
        if encode:
            cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 95])
    return time.perf_counter() - t0


def timed(fn) -> float:
    out = common.OUT / "ingest_bench_store"
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    fn(out)
    return time.perf_counter() - t0


def bench(label, n, rounds, contenders) -> list[list[str]]:
    times = {k: [] for k in contenders}
    for r in range(rounds):
        for k, fn in contenders.items():
            times[k].append(fn())
        print(
            f"{label} round {r}: " + ", ".join(f"{k} {n / v[-1]:.0f}/s" for k, v in times.items()),
            flush=True,
        )
    med = {k: common.median(v) for k, v in times.items()}
    base, one, two = med["bare"], med["1 worker"], med.get("2 workers")
    rows = [[label, f"{n / base:.0f}", f"{n / one:.0f}", f"{base / one:.2f}"]]
    rows[0] += [f"{n / two:.0f}", f"{one / two:.2f}"] if two else ["-", "-"]
    return rows


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--frames", type=int, default=700, help="frames per sequence (3 sequences)")
    p.add_argument("--size", default="640x192")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--only", choices=["kitti", "mcap", "rss"])
    p.add_argument(
        "--mcap-repeats", type=int, default=1, help="the MCAP log holds the frames this many times"
    )
    args = p.parse_args()
    w, h = (int(v) for v in args.size.split("x"))
    src = common.synthetic_kitti(args.frames, 3, w, h)
    paths = sorted(src.glob("sequences/*/image_2/*.png"))
    n = len(paths)
    rows = [
        ["case", "bare frames/s", "1 worker frames/s", "ratio", "2 workers frames/s", "2w / 1w"]
    ]
    if args.only == "rss":
        print(common.table(bench_rss(src, n)))
        return
    if args.only in (None, "kitti"):
        for encoding in ("png", "jpeg"):
            enc = encoding == "jpeg"
            rows += bench(
                f"kitti {encoding} ({'re-encode' if enc else 'passthrough'})", n, args.rounds,
                {
                    "bare": lambda enc=enc: bare_kitti(paths, enc),
                    "1 worker": lambda e=encoding: timed(lambda o: ingest_kitti(src, o, encoding=e, progress=False, workers=1)),
                    "2 workers": lambda e=encoding: timed(lambda o: ingest_kitti(src, o, encoding=e, progress=False, workers=2)),
                },
            )  # fmt: skip
    if args.only in (None, "mcap"):
        rows += bench_mcap(src, args.rounds, args.mcap_repeats)
    print()
    print(f"{n} frames {w}x{h}; medians of {args.rounds} rounds")
    print(common.table(rows))
    if args.only is None:
        print()
        print(common.table(bench_rss(src, n)))
    # The targets (docs/ingest.md): re-encoding ingest >= 0.9x the bare loop with one worker,
    # and >= 1.7x one worker with two. Passthrough rows are an extra, stricter comparison.
    summary = []
    for case, _, _, ratio, _, scale in rows[1:]:
        if "re-encode" not in case and "-> png" not in case:
            continue
        name = case.split(" (")[0].replace(" -> ", "_to_").replace(" ", "_")
        for what, value, target in (("1w_vs_bare", ratio, 0.9), ("2w_vs_1w", scale, 1.7)):
            ok = float(value) >= target
            summary.append(
                f"bench: ingest_{name}_{what} ratio={value} target={target} {'pass' if ok else 'FAIL'}"
            )
    full = args.only is None and args.mcap_repeats == 1
    common.save_summary(
        "ingest_speed" if full else f"ingest_speed_{args.only or 'repeats'}", summary
    )


def bench_rss(src, n: int) -> list[list[str]]:
    """Peak memory of ``ingest mcap --workers 2`` (parent + workers, summed, sampled every
    20 ms) over a log and over the same log three times as long: bounded memory means the
    peak does not grow with the log."""
    import subprocess
    import sys

    rows = [["log", "frames", "MB on disk", "peak RSS, all processes (MiB)", "seconds"]]
    for repeats in (1, 3):
        log = common.synthetic_mcap(src, repeats)
        out = common.OUT / "ingest_rss_store"
        shutil.rmtree(out, ignore_errors=True)
        cmd = [sys.executable, "-m", "ingest.cli", "mcap", str(log), "--out", str(out)]
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd + ["--workers", "2", "-q"], cwd=common.ROOT)
        peak = 0
        while proc.poll() is None:
            peak = max(peak, common.tree_rss(proc.pid))
            time.sleep(0.02)
        if proc.returncode != 0:
            raise SystemExit(f"{cmd} failed with exit code {proc.returncode}")
        rows.append(
            [
                log.name,
                str(n * repeats),
                f"{log.stat().st_size / 1e6:.0f}",
                f"{peak / 2**20:.0f}",
                f"{time.perf_counter() - t0:.1f}",
            ]
        )
    return rows


def bench_mcap(src, rounds, repeats) -> list[list[str]]:
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    from ingest.from_mcap import McapOptions, ingest_mcap

    log = common.synthetic_mcap(src, repeats)

    def bare(encode: bool) -> float:
        t0 = time.perf_counter()
        with open(log, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            for _, _, _, msg in reader.iter_decoded_messages(topics=["/camera/image"]):
                bgr = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_COLOR)
                if encode:
                    cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        return time.perf_counter() - t0

    n = repeats * sum(1 for _ in src.glob("sequences/*/image_2/*.png"))  # frames in the log
    rows = []
    for encoding in ("auto", "png"):
        enc = encoding == "png"
        rows += bench(
            f"mcap jpeg {'-> png' if enc else 'passthrough'} ({n} frames)", n, rounds,
            {
                "bare": lambda enc=enc: bare(enc),
                "1 worker": lambda e=encoding: timed(lambda o: ingest_mcap([log], o, McapOptions(encoding=e), progress=False, workers=1)),
                "2 workers": lambda e=encoding: timed(lambda o: ingest_mcap([log], o, McapOptions(encoding=e), progress=False, workers=2)),
            },
        )  # fmt: skip
    return rows


if __name__ == "__main__":
    main()
