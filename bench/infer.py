"""Benchmark ``deploy infer``: frames/s per runtime against the bare network, and memory.

For each size (the demo's eighth-width 320x96 model, the paper's full 1280x384 one) a model of
random weights (speed does not depend on the weights) is exported as TorchScript and ONNX, then
in alternating rounds, per runtime (eager PyTorch from the checkpoint, TorchScript, ONNX Runtime):

* **bare**: the runner's step on pre-decoded, pre-resized uint8 frames in memory, state carried
  and reset as infer does: the network alone, in frame pairs per second;
* **infer**: the whole ``deploy.infer.infer`` call over a synthetic MCAP log at that size (open,
  JPEG decode, resize, step, composition, KITTI/TUM/summary writing, metrics), in frame pairs
  estimated per second of wall time: the same unit as bare.

The ratio infer / bare is the share of the network's speed the pipeline keeps (target >= 0.8).
Beside it, what the ratio is made of: **loop** = the call's frame loop alone
(``InferResult.seconds``: decode, resample, step, compose), its pairs/s and loop / bare;
**fixed s** = the rest of the call (opening the model and the log, the KITTI / TUM / summary
files, the metrics), which a longer log amortises; **decode / step** = the decode thread's work
a frame (read, JPEG decode, resample, timed alone) over the bare step: the work that shares the
cores with the network. The MCAP log carries a calibration (the first sequence's), as ``deploy
infer`` needs one to resample from.
``--only rss``: peak resident memory of a ``deploy infer`` process (ONNX, demo size, with
``--mcap-out``) over a 2100-frame and a 6300-frame log: bounded memory means the two match.
With a CUDA GPU, ``--gpu`` adds the bare eager forward at 1280x384 in fp32, bf16 + channels-last
and bf16 + channels-last + torch.compile.

    python bench/infer.py                # both sizes, 3 rounds; prints tables (medians)
    python bench/infer.py --only rss
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import threading
import time

import common  # noqa: F401  (puts the project on sys.path)
import numpy as np
import torch
from common import OUT, median, synthetic_kitti, synthetic_mcap, table, tree_rss

SIZES = {
    # name: (width multiplier, W, H, frames in the log, rounds)
    "demo 320x96 w0.125": (0.125, 320, 96, None, None),
    "paper 1280x384 w1": (1.0, 1280, 384, 12, 1),
}
RUNTIMES = ("eager", "torchscript", "onnx")


def _checkpoint(width: float, w: int, h: int):
    from core.model import build_model
    from trainer import checkpoint as ckpt
    from trainer.config import config_to_dict, load_config

    d = OUT / f"infer_model_w{width}_{w}x{h}" / "run" / "epoch_0000"
    if not (d / "meta.json").is_file():
        cfg = load_config(
            None,
            [f"model.width={width}", f"model.image_width={w}", f"model.image_height={h}"]
            + ["model.dropout=0.0", "data.clip_length=5"],
        )
        torch.manual_seed(0)
        model = build_model(cfg.model)
        ckpt.save(
            d, {"model": model.state_dict(), "epoch": 0, "step": 0, "config": config_to_dict(cfg)}
        )
    return d


def _models(width, w, h) -> dict[str, object]:
    from deploy.export import export_model

    ck = _checkpoint(width, w, h)
    models = {"eager": ck}
    for rt in ("torchscript", "onnx"):
        out = ck.parent.parent / rt
        if not (out / "model.json").is_file():
            t = time.perf_counter()
            export_model(ck, rt, out, overwrite=True)
            print(f"  exported {rt} in {time.perf_counter() - t:.1f} s")
        models[rt] = out
    return models


def _log(w: int, h: int, frames: int | None):
    if frames is None:  # the ingest benchmark's cached 3 x 700 frames back to back, demo size
        return synthetic_mcap(synthetic_kitti(700, 3, w, h), calibrated=True)
    return synthetic_mcap(synthetic_kitti(frames, 1, w, h), calibrated=True)


def _decoded(log, size) -> list[np.ndarray]:
    import cv2

    from deploy.sources import open_source

    # the network's throughput only needs frames of its size (the camera does not matter here)
    return [
        cv2.resize(f.rgb, size, interpolation=cv2.INTER_AREA)
        for f in open_source(log).frames()
        if f.rgb is not None
    ]


def decode_ms(log, camera) -> float:
    """ms a frame of what ``deploy infer``'s decode thread does, alone on this thread: read the
    log's frames (MCAP chunks, JPEG decode) and resample each into the model's camera. In the
    call it runs beside the network, on the same cores."""
    from core.camera import canonical_frame
    from deploy.sources import open_source

    src = open_source(log)
    t, n = time.perf_counter(), 0
    for f in src.frames():
        if f.rgb is not None:
            canonical_frame(f.rgb, src.intrinsics, camera, "bench")
            n += 1
    return (time.perf_counter() - t) / n * 1e3


def bare_fps(runner, frames: list[np.ndarray], reset_every: int) -> float:
    runner.reset()
    runner.step(frames[0], frames[1])  # warm-up (allocations, ORT's first-run planning)
    runner.reset()
    t = time.perf_counter()
    pairs = 0
    for a, b in zip(frames[:-1], frames[1:], strict=True):
        if reset_every and pairs == reset_every:
            runner.reset()
            pairs = 0
        runner.step(a, b)
        pairs += 1
    return (len(frames) - 1) / (time.perf_counter() - t)


def bench_size(label: str, rounds: int) -> list[list[str]]:
    from deploy.infer import infer
    from deploy.runtime import open_model

    width, w, h, frames, size_rounds = SIZES[label]
    rounds = size_rounds or rounds
    print(f"{label}: preparing")
    models = _models(width, w, h)
    log = _log(w, h, frames)
    decoded = _decoded(log, (w, h))
    opened = {rt: open_model(models[rt]) for rt in RUNTIMES}
    bare: dict[str, list[float]] = {rt: [] for rt in RUNTIMES}
    piped: dict[str, list[float]] = {rt: [] for rt in RUNTIMES}
    loop: dict[str, list[float]] = {rt: [] for rt in RUNTIMES}
    fixed: dict[str, list[float]] = {rt: [] for rt in RUNTIMES}
    dec: list[float] = []
    for r in range(rounds):
        dec.append(decode_ms(log, opened["eager"].camera))
        for rt in RUNTIMES if r % 2 == 0 else RUNTIMES[::-1]:
            o = opened[rt]
            bare[rt].append(bare_fps(o.runner, decoded, o.reset_every))
            t = time.perf_counter()
            res = infer(
                models[rt], log, OUT / f"infer_out_{rt}", progress=False, log=lambda s: None
            )
            # the whole call (open, decode, step, compose, KITTI/TUM/summary writing, metrics),
            # in frame pairs estimated, as the bare loop counts; and apart, its frame loop
            # (res.seconds: decode, resample, step, compose) and what is left: the call's fixed
            # costs (opening the model and the log, the files, the metrics), which a longer
            # log amortises and the frame loop does not
            wall = time.perf_counter() - t
            piped[rt].append((res.estimated - 1) / wall)
            loop[rt].append((res.estimated - 1) / res.seconds)
            fixed[rt].append(wall - res.seconds)
        print(f"  round {r + 1}/{rounds} done")
    rows = [["size", "runtime", "bare pairs/s", "infer pairs/s", "infer/bare", "vs eager bare"]]
    rows[0] += ["loop pairs/s", "loop/bare", "fixed s", "decode / step"]
    eager_bare = median(bare["eager"])
    d = median(dec)
    for rt in RUNTIMES:
        b, p, lp = median(bare[rt]), median(piped[rt]), median(loop[rt])
        rows.append([label, rt, f"{b:.1f}", f"{p:.1f}", f"{p / b:.2f}", f"{p / eager_bare:.2f}"])
        # decode / step: the decode thread's work a frame over the bare network's step
        rows[-1] += [f"{lp:.1f}", f"{lp / b:.2f}", f"{median(fixed[rt]):.2f}", f"{d * b / 1e3:.2f}"]
    print(f"  ({len(decoded)} frames, {rounds} round(s), {torch.get_num_threads()} torch threads; "
          f"decode + resample alone {d:.2f} ms a frame)")  # fmt: skip
    return rows


def bench_rss() -> list[list[str]]:
    """Peak RSS of `deploy infer` (ONNX, demo size, --mcap-out) on a short and a 3x longer log."""
    width, w, h, _, _ = SIZES["demo 320x96 w0.125"]
    models = _models(width, w, h)
    kitti = synthetic_kitti(700, 3, w, h)
    rows = [["log", "frames", "peak RSS MiB", "seconds"]]
    for repeats in (1, 3):
        log = synthetic_mcap(kitti, repeats, calibrated=True)
        out = OUT / f"infer_rss_{repeats}"
        cmd = [sys.executable, "-m", "deploy.cli", "infer", str(models["onnx"]), str(log)]
        cmd += ["--out", str(out), "--mcap-out", "-q"]
        t = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, cwd=common.ROOT)
        peak = 0
        stop = threading.Event()

        def sample(pid=proc.pid, stop=stop):
            nonlocal peak
            while not stop.is_set():
                peak = max(peak, tree_rss(pid))
                time.sleep(0.02)

        th = threading.Thread(target=sample, daemon=True)
        th.start()
        rc = proc.wait()
        stop.set()
        th.join()
        if rc != 0:
            raise SystemExit(f"deploy infer failed ({rc}): {' '.join(cmd)}")
        n = 2100 * repeats
        rows.append([log.name, str(n), f"{peak / 2**20:.0f}", f"{time.perf_counter() - t:.1f}"])
    return rows


def bench_gpu(frames: int = 50) -> list[list[str]]:
    """Bare eager step at 1280x384 on the GPU: fp32, bf16 + channels-last, + torch.compile."""
    from core.model import ModelConfig, build_model
    from deploy.streaming import StepModule

    dev = torch.device("cuda")
    rows = [["GPU 1280x384 w1", "pairs/s"]]
    for label, bf16, cl, comp in (
        ("fp32", False, False, False),
        ("bf16 + channels-last", True, True, False),
        ("bf16 + channels-last + compile", True, True, True),
    ):
        model = build_model(ModelConfig(dropout=0.0)).eval()
        step = StepModule(model).to(dev)
        if cl:
            step = step.to(memory_format=torch.channels_last)
        fn = torch.compile(step) if comp else step
        prev = torch.randint(0, 256, (1, 384, 1280, 3), dtype=torch.uint8, device=dev)
        state = [torch.zeros(s, device=dev) for s in step.state_shapes]
        with torch.inference_mode(), torch.autocast("cuda", torch.bfloat16, enabled=bf16):
            for _ in range(5):
                out = fn(prev, prev, *state)
            torch.cuda.synchronize()
            t = time.perf_counter()
            for _ in range(frames):
                out = fn(prev, prev, *state)
                state = list(out[1:])
            torch.cuda.synchronize()
        rows.append([label, f"{frames / (time.perf_counter() - t):.1f}"])
    return rows


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--only", choices=["demo", "paper", "rss", "gpu"])
    p.add_argument("--gpu", action="store_true", help="also the GPU figures (needs CUDA)")
    args = p.parse_args()
    OUT.mkdir(exist_ok=True)
    summary = []
    if args.only in (None, "demo", "paper"):
        rows = []
        for label in SIZES:
            if args.only is None or label.startswith(args.only):
                part = bench_size(label, args.rounds)
                rows += part if not rows else part[1:]
        print(table(rows))
        for size, rt, _, _, ratio, *_ in rows[1:]:
            name = f"infer_{size.split()[0]}_{rt}"
            ok = float(ratio) >= 0.8
            summary.append(f"bench: {name} ratio={ratio} target=0.80 {'pass' if ok else 'FAIL'}")
    if args.only in (None, "rss"):
        rss = bench_rss()
        print(table(rss))
        growth = float(rss[2][2]) / float(rss[1][2])  # 3x the frames: memory must not follow
        ok = growth <= 1.1
        summary.append(
            f"bench: infer_rss_3x_log ratio={growth:.2f} target=1.10 {'pass' if ok else 'FAIL'}"
        )
    if args.only == "gpu" or args.gpu:
        if not torch.cuda.is_available():
            raise SystemExit("no CUDA GPU here")
        print(table(bench_gpu()))
    if summary:  # last lines, one per target; saved for scripts/bench_docs.py
        common.save_summary("infer" if args.only is None else f"infer_{args.only}", summary)


if __name__ == "__main__":
    main()
