"""Training throughput: the machine's ceiling, the network's bare steps and the trainer.

The default run (issue 25) measures, side by side in one process: the machine's fp32 and bf16
matrix throughput (a 2048 x 2048 GEMM, and the network's own conv / linear layers at one
step's shapes), the network's bare training step (synthetic in-memory batch, no data path) in
fp32 and in bf16 + channels-last, and the trainer's ``--local`` on the demo recipe (frames
rendered at 620x188, resampled into the model's 320x96 camera, the frame cache and the
precision of configs/cpu-demo.toml) for ``--epochs`` epochs (the cache is filled before the
first; epochs 2+ are the steady state), plus the bare steps at an encoder-bound width (0.5 at
640x192). Summary lines: ``train_vs_bare_fp32`` (trainer, epochs 2+, against the bare fp32
step; target 1.5), ``train_bf16_vs_fp32`` (bare steps at width 0.5; target 2.0) and
``train_data_wait`` (epochs 2+; target 0.05). ``--profile`` prints torch.profiler's top ops
of the bare step in both precisions.

The older rows (``--plain``): a plain PyTorch loop against the trainer, alone and under Ray
Train.

Every row trains the same model (the demo's: eighth width, 320x96, T = 5, AMSGrad, grad clip)
on the same store (synthetic worlds, cached under bench-out/) with the same clips per rank and
step, for one epoch:

* **plain**: ``ClipDataset`` + ``DataLoader`` + model + ``pose_loss`` + optimizer step, nothing
  else (no Ray, no DDP, no checkpoint, no validation): the floor of what training can cost;
* **local**: the trainer's ``--local`` (``trainer.loop.run`` with world size 1): the same, plus
  its metrics, the learning-rate schedule, the EMA of the weights, validation and a checkpoint;
* **ray 1w / ray 2w**: ``trainer.launch.fit`` with 1 and 2 Ray Train workers (DDP over gloo
  for 2; each worker holds one CPU and one torch thread, as Ray gives 1-CPU actors).

Per row: clip pairs/s (epoch's training loop only), seconds per optimizer step, the fraction of
the loop spent waiting for data, and for Ray the start-up seconds (``fit()`` wall time less the
epoch); the achieved FLOP/s (3 x the forward FLOPs of the pairs trained, counted from the
model's own conv and linear layers) against the FLOP/s this machine gives for those same layers
run alone, forward and backward, at the same batch (the practical ceiling).

Targets: the trainer's per-step time at world size 1 within 10 % of the plain loop's, and data
wait under 5 %.

    python bench/train.py [--sequences 8] [--frames 160] [--rounds 3] [--epochs 3]
    python bench/train.py --profile        # top ops of the bare step, fp32 and bf16
    python bench/train.py --plain [--no-ray]   # plain loop vs --local vs Ray Train
    python bench/train.py --options      # --local under each CPU speed option, one epoch each
    python bench/train.py --layouts      # the demo's 4 clips a step: 2 DDP workers or 1 worker
    python bench/train.py --gpu [...]    # the GPU bench, bench/train_gpu.py (its --help)
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import common  # noqa: F401  (puts the project on sys.path)
import torch
from common import (
    OUT,
    ceiling_flops,
    forward_flops,
    gemm_flops,
    median,
    save_summary,
    synthetic_kitti,
    table,
)

DEMO = [
    "model.width=0.125",
    "model.image_width=320",
    "model.image_height=96",
    "model.dropout=0.0",
    "data.clip_length=5",
    "data.clip_stride=4",
    "data.max_skip=2",
    "data.hflip_prob=0.5",
    "data.tflip_prob=0.0",
    "data.num_workers=1",
    "optim.lr=3e-4",
    "optim.beta=1000.0",
    "optim.grad_clip=1.0",
    "optim.ema_decay=0.995",
    "epochs=1",
    "checkpoint.keep=0",
    "runtime.log_every=1000000",
]


def store(sequences: int, frames: int) -> Path:
    from ingest.from_kitti import ingest_kitti

    src = synthetic_kitti(frames, sequences, 320, 96)
    out = OUT / f"train_store_{sequences}x{frames}"
    if not (out / "manifest.json").is_file():
        ingest_kitti(src, out, progress=False)
    return out


def config(store_dir: Path, run_dir: Path, batch: int, extra=()):
    from core.store import ClipStore
    from trainer.config import load_config

    names = ClipStore.open(store_dir).sequences
    return load_config(
        None,
        [
            *DEMO,
            f"data.store={json.dumps(str(store_dir))}",
            f"run_dir={json.dumps(str(run_dir))}",
            f"data.train_sequences={json.dumps(names)}",
            "data.val_sequences=[]",
            f"optim.batch_size={batch}",
            *extra,
        ],
    )


# ------------------------------------------------------------------------------------------
# The rows


def plain(cfg) -> dict:
    """The floor: data, forward, loss, backward, clip, step; nothing else."""
    from torch.utils.data import DataLoader

    from core.loss import normalise_frames, pose_loss
    from core.model import build_model
    from core.store import ClipSampler, ClipStore
    from core.store.clips import collate_clips
    from trainer.loop import make_datasets  # the same clips and augmentation as the trainer

    torch.manual_seed(cfg.seed)
    d = cfg.data
    ds, _ = make_datasets(cfg, ClipStore.open(d.store))
    loader = DataLoader(
        ds,
        batch_size=cfg.optim.batch_size,
        sampler=ClipSampler(len(ds), seed=cfg.seed),
        num_workers=d.num_workers,
        collate_fn=collate_clips,
    )
    from trainer.schedule import make_optimizer

    model = build_model(cfg.model).train()
    opt = make_optimizer(model, cfg.optim)
    t0, wait, steps, clips = time.perf_counter(), 0.0, 0, 0
    it = iter(loader)
    while True:
        w = time.perf_counter()
        batch = next(it, None)
        wait += time.perf_counter() - w
        if batch is None:
            break
        pred, _ = model(normalise_frames(batch["frames"]))
        loss = pose_loss(pred, batch["poses"], cfg.optim.beta)[0]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.optim.grad_clip)
        opt.step()
        steps += 1
        clips += len(batch["sequence"])
    dt = time.perf_counter() - t0
    pairs = clips * (d.clip_length - 1)
    return {"pairs_s": pairs / dt, "step_s": dt / steps, "wait": wait / dt, "pairs": pairs}


def _epoch_record(run_dir: Path) -> dict:
    recs = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return next(r for r in recs if r["kind"] == "epoch")


def local(cfg) -> dict:
    from trainer.loop import LocalContext, run

    shutil.rmtree(cfg.run_dir, ignore_errors=True)
    run(cfg, LocalContext(cfg.run_dir), log=lambda s: None)
    r = _epoch_record(Path(cfg.run_dir))
    steps = -(-r["clips"] // cfg.optim.batch_size)
    return {
        "pairs_s": r["pairs_per_s"],
        "step_s": r["seconds"] / steps,
        "wait": r["data_wait_fraction"],
        "pairs": r["clips"] * (cfg.data.clip_length - 1),
    }


def ray_fit(cfg, workers: int) -> dict:
    from trainer.launch import fit

    shutil.rmtree(cfg.run_dir, ignore_errors=True)
    cfg.scaling.num_workers = workers
    t = time.perf_counter()
    fit(cfg, progress=False, log=lambda s: None)
    wall = time.perf_counter() - t
    r = _epoch_record(Path(cfg.run_dir))
    steps = -(-r["clips"] // (cfg.optim.batch_size * workers))
    return {
        "pairs_s": r["pairs_per_s"],
        "step_s": r["seconds"] / steps,
        "wait": r["data_wait_fraction"],
        "pairs": r["clips"] * (cfg.data.clip_length - 1),
        "startup_s": wall - r["seconds"],
    }


# The same 4 clips a step and epoch, laid out over this machine's 2 CPUs in two ways.
LAYOUTS = {
    "2 workers x 2 clips, 1 thread (DDP)": (2, 2, ["runtime.threads=1"]),
    "1 worker x 4 clips, 2 threads": (
        1,
        4,
        ["runtime.threads=2", "scaling.cpus_per_worker=2.0"],
    ),
}


def layouts(st: Path, rounds: int) -> None:
    """Ray Train (the demo's path: ``fit()``) under each LAYOUTS row, alternating rounds."""
    res: dict[str, list[dict]] = {k: [] for k in LAYOUTS}
    for r in range(rounds):
        for name in LAYOUTS if r % 2 == 0 else reversed(list(LAYOUTS)):
            workers, batch, extra = LAYOUTS[name]
            cfg = config(st, OUT / "train_run", batch, extra)
            out = ray_fit(cfg, workers)
            out["loss"] = _epoch_record(Path(cfg.run_dir))["train_loss"]
            res[name].append(out)
            print(f"  round {r + 1}/{rounds}: {name}: {out['pairs_s']:.1f} pairs/s", flush=True)
    base = median([x["pairs_s"] for x in res[next(iter(LAYOUTS))]])
    rows = [["layout", "pairs/s", "s/step", "vs DDP", "data wait", "loss after the epoch"]]
    for name, runs in res.items():
        ps = median([x["pairs_s"] for x in runs])
        rows.append([name, f"{ps:.1f}", f"{median([x['step_s'] for x in runs]):.3f}",
                     f"{ps / base:.2f}", f"{median([x['wait'] for x in runs]):.1%}",
                     " ".join(f"{x['loss']:.4f}" for x in runs)])  # fmt: skip
    print()
    print(table(rows))
    ratio = median([x["pairs_s"] for x in res[list(LAYOUTS)[1]]]) / base
    line = (
        f"bench: train_demo_layout_speedup ratio={ratio:.2f} target=1.50 "
        f"{'pass' if ratio >= 1.5 else 'FAIL'}"
    )
    save_summary("train_layouts", [line])


OPTIONS = {
    # name: overrides on top of the demo config (the trainer's --local, this process)
    "default (2 threads)": [],
    "1 thread": ["runtime.threads=1"],
    "channels-last": ["runtime.channels_last=true"],
    "no loader worker": ["data.num_workers=0"],
    "2 loader workers": ["data.num_workers=2"],
    "fp32 (runtime.precision)": ['runtime.precision="fp32"'],
    "bf16 (runtime.precision)": ['runtime.precision="bf16"'],
    "torch.compile": ["runtime.compile=true"],
}


def options(st: Path, batch: int) -> None:
    """One ``--local`` epoch per CPU speed option (first epoch: torch.compile's compile time
    is inside its row, said so), pairs/s against the default's."""
    rows = [["option", "pairs/s", "vs default", "data wait", "loss"]]
    base = None
    threads = torch.get_num_threads()
    for name, extra in OPTIONS.items():
        torch.set_num_threads(threads)  # runtime.threads of a row must not leak into the next
        cfg = config(st, OUT / "train_run", batch, extra)
        try:
            r = local(cfg)
        except Exception as exc:  # an option this CPU or build lacks: say so, go on
            rows.append([name, "-", "-", "-", f"failed: {type(exc).__name__}: {exc}"[:60]])
            continue
        loss = _epoch_record(Path(cfg.run_dir))["train_loss"]
        base = base or r["pairs_s"]
        rows.append([name, f"{r['pairs_s']:.1f}", f"{r['pairs_s'] / base:.2f}",
                     f"{r['wait']:.1%}", f"{loss:.4f}"])  # fmt: skip
        print(f"  {name}: {r['pairs_s']:.1f} pairs/s", flush=True)
    print()
    print(table(rows))
    print("(one epoch each; torch.compile's row includes its compile time)")


# ------------------------------------------------------------------------------------------
# The machine's ceiling, the network's bare steps and the trainer, side by side


def bare_step(cfg, precision: str, steps: int = 12, batch=None, compile: bool = False) -> dict:
    """The network's own training step with a synthetic in-memory batch (no data path, no
    metrics, no EMA): forward, fp32 loss, backward, foreach clip, the trainer's optimizer. In
    ``precision`` as the trainer runs it ("bf16": autocast + channels-last), compiled as
    ``runtime.compile = true`` compiles it (inductor, static shapes; the first two steps,
    where it compiles, are not timed)."""
    from core.loss import pose_loss
    from core.model import build_model
    from trainer.schedule import make_optimizer

    torch.manual_seed(0)
    m = cfg.model
    b, t = batch or (cfg.optim.batch_size, cfg.data.clip_length)
    model = build_model(m).train()
    if precision == "bf16":
        model = model.to(memory_format=torch.channels_last)
    opt = make_optimizer(model, cfg.optim)
    net = torch.compile(model, dynamic=False) if compile else model
    x = torch.rand(b, t, 3, m.image_height, m.image_width) - 0.5
    y = torch.randn(b, t - 1, 6) * 0.1
    times = []
    for _ in range(steps + 2):
        s0 = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
            pred, _ = net(x)
        loss = pose_loss(pred, y, cfg.optim.beta)[0]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.optim.grad_clip, foreach=True)
        opt.step()
        times.append(time.perf_counter() - s0)
    step = median(times[2:])
    return {"pairs_s": b * (t - 1) / step, "step_s": step}


def trainer_epochs(cfg) -> list[dict]:
    """``--local`` for ``cfg.epochs``: every epoch's record (pairs/s of its training loop,
    data wait); the trainer's line on filling the frame cache (before epoch 0) is printed."""
    from trainer.loop import LocalContext, run

    shutil.rmtree(cfg.run_dir, ignore_errors=True)
    lines: list[str] = []
    t = time.perf_counter()
    run(cfg, LocalContext(cfg.run_dir), log=lines.append)
    print(f"  trainer: {time.perf_counter() - t:.1f} s for {cfg.epochs} epochs (validation and "
          f"checkpoints included); " + "; ".join(x for x in lines if "cached" in x))  # fmt: skip
    recs = [json.loads(x) for x in (Path(cfg.run_dir) / "metrics.jsonl").read_text().splitlines()]
    return [r for r in recs if r["kind"] == "epoch"]


def frame_costs(st: Path, cfg, n: int = 60) -> tuple[float, float]:
    """Median milliseconds a frame to decode (PNG) and to resample into the model's camera."""
    from core.camera import canonical_frame
    from core.store import ClipStore
    from core.store.clips import sequence_camera

    store = ClipStore.open(st)
    name = store.sequences[0]
    src, dst = sequence_camera(store, name), cfg.model.camera
    dec, res = [], []
    for i in range(min(n, store.num_frames(name))):
        t = time.perf_counter()
        img = store.image(name, i)
        t1 = time.perf_counter()
        canonical_frame(img, src, dst, "bench")
        dec.append(t1 - t)
        res.append(time.perf_counter() - t1)
    return 1e3 * median(dec), 1e3 * median(res)


DEMO_RECIPE = [
    "data.num_workers=0",
    "data.cache_mb=2048",
    'runtime.precision="auto"',
    "runtime.compile=false",
]
"""configs/cpu-demo.toml's data path, precision and compile, on top of DEMO."""

BARE = (("fp32", False), ("bf16", False), ("bf16", True))
"""The bare steps: (precision, compiled); the first is the baseline every ratio divides by."""


def _bare_name(p: str, compiled: bool) -> str:
    return p + (" + compile" if compiled else "")


def ceiling(a) -> None:
    """Machine ceilings, the bare fp32 and bf16 steps and the trainer on the demo recipe in
    one run; the three summary lines of issue 25."""
    from core.model import build_model
    from ingest.from_kitti import ingest_kitti
    from trainer import precision as prec

    w, h = a.source_size
    src = synthetic_kitti(a.frames, a.sequences, w, h)
    st = OUT / f"train_store_{a.sequences}x{a.frames}_{w}x{h}"
    if not (st / "manifest.json").is_file():
        ingest_kitti(src, st, progress=False)
    units = prec.cpu_bf16_units()
    print(f"store {st} ({a.sequences} x {a.frames} frames at {w}x{h}, resampled to 320x96); "
          f"{torch.get_num_threads()} torch threads; bf16 units: {units or 'none'}")  # fmt: skip
    cfg = config(st, OUT / "train_run", a.batch, [*DEMO_RECIPE, f"epochs={a.epochs}"])
    bare: dict[str, list[dict]] = {_bare_name(*k): [] for k in BARE}
    for r in range(a.rounds):
        for p, c in BARE if r % 2 == 0 else BARE[::-1]:
            bare[_bare_name(p, c)].append(bare_step(cfg, p, compile=c))
        print(f"  round {r + 1}/{a.rounds}: bare " + ", ".join(
            f"{k} {v[-1]['pairs_s']:.1f}" for k, v in bare.items()) + " pairs/s", flush=True)  # fmt: skip
    decode_ms, resample_ms = frame_costs(st, cfg)
    epochs = trainer_epochs(cfg)
    steady = epochs[1:] or epochs
    train_ps = median([e["pairs_per_s"] for e in steady])
    wait = median([e["data_wait_fraction"] for e in steady])
    trained_in = prec.resolve("auto", torch.device("cpu"))[0]
    # the same recipe compiled (runtime.compile = true: what "auto" picks on this CPU)
    compiled = None
    if prec.resolve_compile("auto", torch.device("cpu"))[0]:
        ccfg = config(st, OUT / "train_run", a.batch,
                      [*DEMO_RECIPE, f"epochs={a.epochs}", "runtime.compile=true"])  # fmt: skip
        compiled = trainer_epochs(ccfg)
    # an encoder-bound width (the paper's channels at half width, 640x192), bare steps only
    wide = config(st, OUT / "train_run", 2, ["model.width=0.5", "model.image_width=640",
                                             "model.image_height=192", "data.clip_length=3"])  # fmt: skip
    wide_res = {p: [] for p in ("fp32", "bf16")}
    for r in range(max(1, a.rounds - 1)):
        for p in ("fp32", "bf16") if r % 2 == 0 else ("bf16", "fp32"):
            wide_res[p].append(bare_step(wide, p, steps=4))

    model = build_model(cfg.model)
    T, b = cfg.data.clip_length, a.batch
    x = torch.rand(b, T, 3, cfg.model.image_height, cfg.model.image_width) - 0.5
    fwd, shapes = forward_flops(model, x)
    per_pair = fwd / (b * (T - 1))
    peaks = {
        "GEMM 2048 fp32": gemm_flops(torch.float32),
        "GEMM 2048 bf16": gemm_flops(torch.bfloat16),
        "own layers fp32": ceiling_flops(shapes),
        "own layers bf16": ceiling_flops(shapes, bf16=True),
    }
    b32, b16, b16c = (median([x["pairs_s"] for x in bare[_bare_name(*k)]]) for k in BARE)
    w32, w16 = (median([x["pairs_s"] for x in wide_res[p]]) for p in ("fp32", "bf16"))
    rows = [["row", "pairs/s", "vs bare fp32", "GFLOP/s", *[f"of {k}" for k in peaks]]]

    def row(name, ps):
        gf = 3 * per_pair * ps
        rows.append([name, f"{ps:.1f}", f"{ps / b32:.2f}", f"{gf / 1e9:.1f}",
                     *[f"{gf / v:.0%}" for v in peaks.values()]])  # fmt: skip

    row("bare step fp32 (no data)", b32)
    row("bare step bf16 + channels-last", b16)
    row("bare step bf16 + channels-last + compile", b16c)
    row(f"trainer --local, first epoch ({trained_in})", epochs[0]["pairs_per_s"])
    row(f"trainer --local, epochs 2+ ({trained_in})", train_ps)
    if compiled:
        row(f"trainer --local + compile, first epoch ({trained_in})", compiled[0]["pairs_per_s"])
        row(f"trainer --local + compile, epochs 2+ ({trained_in})",
            median([e["pairs_per_s"] for e in compiled[1:] or compiled]))  # fmt: skip
    print()
    print(table(rows))
    print("\n" + "  ".join(f"{k}: {v / 1e9:.0f} GFLOP/s" for k, v in peaks.items()))
    frames_step = a.batch * cfg.data.clip_length
    print(f"data path: decode {decode_ms:.2f} ms + resample {resample_ms:.2f} ms a frame "
          f"({w}x{h} -> {cfg.model.image_width}x{cfg.model.image_height}): "
          f"{frames_step * (decode_ms + resample_ms):.0f} ms of work a step without the cache, "
          f"against a bare fp32 step of {1e3 * b * (T - 1) / b32:.0f} ms")  # fmt: skip
    print(f"model: {per_pair / 1e6:.1f} MFLOP per pair forward (x3 with backward); data wait "
          f"first epoch {epochs[0]['data_wait_fraction']:.1%}, epochs 2+ {wait:.1%}; width 0.5 at "
          f"640x192 (2 clips x 3 frames): fp32 {w32:.1f}, bf16 {w16:.1f} pairs/s; medians of "
          f"{a.rounds} alternating rounds (bare), {len(steady)} epoch(s) (trainer)")  # fmt: skip
    ratio = train_ps / b32
    r16 = w16 / w32
    save_summary(
        "train",
        [
            f"bench: train_vs_bare_fp32 ratio={ratio:.2f} target=1.5 "
            f"{'pass' if ratio >= 1.5 else 'FAIL'}",
            f"bench: train_bf16_vs_fp32 ratio={r16:.2f} target=2.0 "
            f"{'pass' if r16 >= 2.0 else 'FAIL'}",
            f"bench: train_data_wait ratio={wait:.3f} target=0.05 "
            f"{'pass' if wait < 0.05 else 'FAIL'}",
        ],
    )


def profile_steps(a) -> None:
    """torch.profiler's top ops (self CPU time) of the bare demo-width step in each precision,
    and compiled in bf16."""
    from torch.profiler import ProfilerActivity, profile

    cfg = config(store(a.sequences, a.frames), OUT / "train_run", a.batch, DEMO_RECIPE)
    for p, c in BARE:
        bare_step(cfg, p, steps=3, compile=c)  # warm up (and compile)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            bare_step(cfg, p, steps=5, compile=c)
        print(f"\n{_bare_name(p, c)}:")
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=12))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sequences", type=int, default=8)
    p.add_argument("--frames", type=int, default=160)
    p.add_argument("--batch", type=int, default=4, help="clips per rank and step")
    p.add_argument("--rounds", type=int, default=3, help="alternating rounds of plain/local")
    p.add_argument("--no-ray", action="store_true", help="skip the Ray Train rows")
    p.add_argument("--options", action="store_true", help="--local under each CPU option")
    p.add_argument(
        "--layouts", action="store_true", help="Ray Train: 2 DDP workers vs 1 with 2 threads"
    )
    p.add_argument(
        "--plain", action="store_true", help="the older rows: a plain loop, --local and Ray"
    )
    p.add_argument(
        "--epochs", type=int, default=3, help="trainer epochs (the first fills the cache)"
    )
    p.add_argument(
        "--source-size", type=lambda v: tuple(map(int, v.split("x"))), default=(620, 188),
        help="WIDTHxHEIGHT of the rendered source frames (default 620x188)",
    )  # fmt: skip
    p.add_argument("--profile", action="store_true", help="top ops of the bare step")
    a = p.parse_args()
    if a.profile:
        profile_steps(a)
        return
    if not (a.options or a.layouts or a.plain):
        ceiling(a)
        return
    st = store(a.sequences, a.frames)
    if a.options:
        options(st, a.batch)
        return
    if a.layouts:
        layouts(st, a.rounds)
        return
    run_dir = OUT / "train_run"
    print(f"store {st} ({a.sequences} x {a.frames} frames, 320x96); {torch.get_num_threads()} "
          f"torch threads in this process")  # fmt: skip
    res: dict[str, list[dict]] = {"plain": [], "local": []}
    for r in range(a.rounds):
        for name in ("plain", "local") if r % 2 == 0 else ("local", "plain"):
            cfg = config(st, run_dir, a.batch)
            res[name].append(plain(cfg) if name == "plain" else local(cfg))
        print(f"  round {r + 1}/{a.rounds}: plain {res['plain'][-1]['pairs_s']:.1f}, local "
              f"{res['local'][-1]['pairs_s']:.1f} pairs/s")  # fmt: skip
    if not a.no_ray:
        for w in (1, 2):
            res[f"ray {w}w"] = [ray_fit(config(st, run_dir, a.batch), w)]
            print(f"  ray {w} worker(s): {res[f'ray {w}w'][0]['pairs_s']:.1f} pairs/s")

    # FLOPs per pair (forward), and the ceiling at one step's shapes
    from core.model import build_model

    cfg = config(st, run_dir, a.batch)
    model = build_model(cfg.model)
    T, b = cfg.data.clip_length, a.batch
    x = torch.rand(b, T, 3, cfg.model.image_height, cfg.model.image_width) - 0.5
    fwd, shapes = forward_flops(model, x)
    per_pair = fwd / (b * (T - 1))
    peak = ceiling_flops(shapes)

    def med(name, key):
        vals = [r[key] for r in res[name] if key in r]
        return median(vals) if vals else None

    base_step = med("plain", "step_s")
    rows = [["run", "pairs/s", "s/step", "vs plain step", "data wait", "Ray start s",
             "GFLOP/s", "of ceiling"]]  # fmt: skip
    for name in res:
        ps, step, wait, start = (med(name, k) for k in ("pairs_s", "step_s", "wait", "startup_s"))
        gf = 3 * per_pair * ps / 1e9
        rows.append([
            name, f"{ps:.1f}", f"{step:.3f}", f"{step / base_step:.2f}", f"{wait:.1%}",
            "-" if start is None else f"{start:.1f}", f"{gf:.2f}", f"{gf * 1e9 / peak:.0%}",
        ])  # fmt: skip
    print()
    print(table(rows))
    print(f"\nmodel: {per_pair / 1e6:.1f} MFLOP per pair forward (x3 with backward); ceiling "
          f"(its own layers alone, fwd+bwd, batch {b}x{T - 1} pairs): {peak / 1e9:.2f} GFLOP/s; "
          f"medians of {a.rounds} round(s) for plain/local, 1 for Ray")  # fmt: skip
    overhead = med("local", "step_s") / base_step
    wait = max(med(n, "wait") for n in res)
    save_summary(
        "train_plain",
        [
            f"bench: train_local_step_vs_plain ratio={overhead:.2f} target=1.10 "
            f"{'pass' if overhead <= 1.10 else 'FAIL'}",
            f"bench: train_data_wait ratio={wait:.3f} target=0.05 "
            f"{'pass' if wait < 0.05 else 'FAIL'}",
        ],
    )


if __name__ == "__main__":
    import sys

    if "--gpu" in sys.argv[1:]:  # the GPU bench takes every other argument
        import train_gpu

        sys.exit(train_gpu.main([x for x in sys.argv[1:] if x != "--gpu"]))
    main()
