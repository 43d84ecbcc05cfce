"""Training throughput: a plain PyTorch loop against the trainer, alone and under Ray Train.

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

    python bench/train.py [--sequences 8] [--frames 160] [--rounds 3] [--no-ray]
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
from common import OUT, median, synthetic_kitti, table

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
# FLOPs


def forward_flops(model: torch.nn.Module, frames: torch.Tensor) -> tuple[float, list]:
    """Forward FLOPs of one call (2 per multiply-add of every Conv2d and Linear), and each
    layer's (module, input shape) as it ran, for the ceiling."""
    flops, shapes = [0.0], []

    def hook(m, inp, out):
        x = inp[0]
        if isinstance(m, torch.nn.Conv2d):
            k = m.kernel_size[0] * m.kernel_size[1] * m.in_channels // m.groups
            flops[0] += 2.0 * k * out.numel()
        else:
            flops[0] += 2.0 * m.in_features * out.numel()
        shapes.append((m, tuple(x.shape)))

    hs = [
        m.register_forward_hook(hook)
        for m in model.modules()
        if isinstance(m, (torch.nn.Conv2d, torch.nn.Linear))
    ]
    with torch.no_grad():
        model(frames)
    for h in hs:
        h.remove()
    return flops[0], shapes


def ceiling_flops(shapes: list, rounds: int = 5) -> float:
    """FLOP/s of the model's own conv/linear layers alone, forward + backward, at the shapes of
    one training step (same ops, no data, no Python loop around them)."""
    import copy

    work = []
    for m, shape in shapes:
        layer = copy.deepcopy(m).train()
        x = torch.randn(shape, requires_grad=True)
        work.append((layer, x))
    flops_fwd = 0.0
    for layer, x in work:
        out = layer(x)
        if isinstance(layer, torch.nn.Conv2d):
            k = layer.kernel_size[0] * layer.kernel_size[1] * layer.in_channels // layer.groups
            flops_fwd += 2.0 * k * out.numel()
        else:
            flops_fwd += 2.0 * layer.in_features * out.numel()
    times = []
    for _ in range(rounds):
        t = time.perf_counter()
        for layer, x in work:
            layer(x).sum().backward()
        times.append(time.perf_counter() - t)
    return 3 * flops_fwd / median(times)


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
    model = build_model(cfg.model).train()
    opt = torch.optim.Adam(model.parameters(), lr=cfg.optim.lr, amsgrad=True)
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
    print(f"bench: train_demo_layout_speedup ratio={ratio:.2f} target=1.50 "
          f"{'pass' if ratio >= 1.5 else 'FAIL'}")  # fmt: skip


OPTIONS = {
    # name: overrides on top of the demo config (the trainer's --local, this process)
    "default (2 threads)": [],
    "1 thread": ["runtime.threads=1"],
    "channels-last": ["runtime.channels_last=true"],
    "no loader worker": ["data.num_workers=0"],
    "2 loader workers": ["data.num_workers=2"],
    "bf16 autocast": ["runtime.bf16=true"],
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
    a = p.parse_args()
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
    ceiling = ceiling_flops(shapes)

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
            "-" if start is None else f"{start:.1f}", f"{gf:.2f}", f"{gf * 1e9 / ceiling:.0%}",
        ])  # fmt: skip
    print()
    print(table(rows))
    print(f"\nmodel: {per_pair / 1e6:.1f} MFLOP per pair forward (x3 with backward); ceiling "
          f"(its own layers alone, fwd+bwd, batch {b}x{T - 1} pairs): {ceiling / 1e9:.2f} GFLOP/s; "
          f"medians of {a.rounds} round(s) for plain/local, 1 for Ray")  # fmt: skip
    overhead = med("local", "step_s") / base_step
    wait = max(med(n, "wait") for n in res)
    print(f"bench: train_local_step_vs_plain ratio={overhead:.2f} target=1.10 "
          f"{'pass' if overhead <= 1.10 else 'FAIL'}")  # fmt: skip
    print(
        f"bench: train_data_wait ratio={wait:.3f} target=0.05 {'pass' if wait < 0.05 else 'FAIL'}"
    )


if __name__ == "__main__":
    import sys

    if "--gpu" in sys.argv[1:]:  # the GPU bench takes every other argument
        import train_gpu

        sys.exit(train_gpu.main([x for x in sys.argv[1:] if x != "--gpu"]))
    main()
