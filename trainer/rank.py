"""One rank's training kit, and its set-up: folders, device, threads, seed, datasets,
precision, model, optimizer and weight average (:func:`set_up`; :func:`trainer.snapshot.resume`
then loads a checkpoint into them), then the DDP wrapper, the loader and the run's "start"
record (:func:`start`). Rank 0 writes metrics.jsonl, TensorBoard files and checkpoints."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import DataLoader

from core.model import build_model
from core.store import ClipDataset, ClipSampler
from trainer import checkpoint as ckpt
from trainer import data, ddp, precision
from trainer.config import TrainConfig
from trainer.ema import WeightAverage
from trainer.runlog import RunLog
from trainer.schedule import make_optimizer, steps_per_epoch


@dataclass
class Rank:
    """Everything rank ``ctx.rank`` of ``ctx.world_size`` trains with. ``model`` is the bare
    network (what the optimizer steps and the checkpoint holds), ``net`` what the steps call
    (DDP-wrapped and compiled as configured); ``step`` counts optimizer steps over the run."""

    cfg: TrainConfig
    ctx: Any  # trainer.loop.LocalContext or RayContext
    say: Callable[[str], None]  # rank 0's log; the others say nothing
    run_dir: ckpt.Location
    work: Path  # rank 0's growing files (metrics, TensorBoard, checkpoints being written)
    device: torch.device
    threads_before: int
    train_ds: ClipDataset
    val_ds: ClipDataset | None
    model: torch.nn.Module
    opt: torch.optim.Optimizer
    ema: WeightAverage | None
    start_epoch: int = 0
    step: int = 0
    net: torch.nn.Module | None = None
    sampler: ClipSampler | None = None
    loader: DataLoader | None = None
    steps_per_epoch: int = 0
    pairs_per_clip: int = 0
    runlog: RunLog | None = None

    @property
    def rank(self) -> int:
        return self.ctx.rank

    @property
    def world(self) -> int:
        return self.ctx.world_size

    @property
    def scored(self) -> torch.nn.Module:
        """The weights that are validated: the average where there is one."""
        return self.ema.model if self.ema is not None else self.net


def _silent(_: str) -> None:
    pass


def _folders(cfg: TrainConfig, rank: int) -> tuple[ckpt.Location, Path]:
    """(the run directory, rank 0's local working folder); on object storage the working
    folder starts from the run directory's metrics.jsonl, so its history carries on."""
    remote = ckpt.is_uri(cfg.run_dir)
    run_dir: ckpt.Location = cfg.run_dir if remote else Path(cfg.run_dir)
    work = ckpt.work_dir(run_dir)
    if not remote:
        run_dir.mkdir(parents=True, exist_ok=True)
    elif rank == 0:
        RunLog.pull(cfg.run_dir, work)
    return run_dir, work


def _device(cfg: TrainConfig, ctx) -> torch.device:
    if cfg.scaling.use_gpu and torch.cuda.is_available():
        torch.cuda.set_device(ctx.local_rank)
        return torch.device("cuda", ctx.local_rank)
    return torch.device("cpu")


def _model(cfg: TrainConfig, device: torch.device, world: int, say):
    """(model, optimizer, weight average or None) in the precision this machine trains in:
    "auto" becomes it, and ``runtime.compile`` true or false (:func:`trainer.ddp.wrap` compiles),
    written into the config (config.toml and every checkpoint say them; validation and the
    eval service read the same)."""
    cfg.runtime.precision, why = precision.resolve(cfg.runtime.precision, device, cfg.runtime.bf16)
    cfg.runtime.bf16 = False
    say(f"trainer: precision {cfg.runtime.precision} ({why})")
    cfg.runtime.compile, why = precision.resolve_compile(cfg.runtime.compile, device, world)
    say(f"trainer: compile {'on' if cfg.runtime.compile else 'off'} ({why})")
    model = build_model(cfg.model).to(device)
    if cfg.runtime.channels_last or (cfg.runtime.precision == "bf16" and device.type == "cpu"):
        model = model.to(memory_format=torch.channels_last)
    opt = make_optimizer(model, cfg.optim)
    ema = WeightAverage(model, cfg.optim.ema_decay) if cfg.optim.ema_decay > 0 else None
    return model, opt, ema


def set_up(cfg: TrainConfig, ctx, log=print) -> Rank:
    """The rank's folders, device, threads (``runtime.threads``), datasets, model, optimizer
    and weight average, from the same seed on every rank (DDP broadcasts rank 0's anyway)."""
    run_dir, work = _folders(cfg, ctx.rank)
    say = log if ctx.rank == 0 else _silent
    device = _device(cfg, ctx)
    threads_before = torch.get_num_threads()
    if cfg.runtime.threads > 0:
        torch.set_num_threads(cfg.runtime.threads)
    torch.manual_seed(cfg.seed)  # same initial weights on every rank (DDP broadcasts anyway)
    train_ds, val_ds = data.open_datasets(cfg, ctx.world_size, say)
    model, opt, ema = _model(cfg, device, ctx.world_size, say)
    return Rank(
        cfg, ctx, say, run_dir, work, device, threads_before, train_ds, val_ds, model, opt, ema
    )


def start(r: Rank) -> None:
    """After the weights are in place: the network the steps call, the training loader (frame
    cache filled), the schedule's length and the run's "start" record."""
    cfg, world = r.cfg, r.world
    r.net = ddp.wrap(r.model, cfg, r.device, world)
    r.sampler, r.loader = data.training_loader(cfg, r.train_ds, r.rank, world, r.device, r.say)
    r.steps_per_epoch = steps_per_epoch(len(r.train_ds), world, cfg.optim.batch_size)
    r.pairs_per_clip = data.pairs_per_clip(cfg)
    r.runlog = RunLog(r.work, r.rank == 0)
    val_clips = len(r.val_ds) if r.val_ds else 0
    r.runlog.write(
        {
            "kind": "start",
            "time": time.time(),
            "epochs": cfg.epochs,
            "start_epoch": r.start_epoch,
            "steps_per_epoch": r.steps_per_epoch,
            "world_size": world,
            "train_clips": len(r.train_ds),
            "val_clips": val_clips,
        }
    )
    r.say(
        f"training {cfg.model.variant} (width {cfg.model.width}, {cfg.model.image_width}x"
        f"{cfg.model.image_height}) on {len(r.train_ds)} clips of {cfg.data.clip_length} frames "
        f"with {world} worker(s); validating on {val_clips} clips"
    )


def finish(r: Rank) -> None:
    """Close the run's files (published: a run of 0 epochs still leaves its start) and give
    the process back its thread count (a process that trains again gets its own)."""
    r.runlog.close()
    r.runlog.publish(r.run_dir)
    torch.set_num_threads(r.threads_before)
