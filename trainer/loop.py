"""The per-worker training function: one rank of data-parallel PoseConvGRU training.

:func:`run` is the whole job of one rank. Under Ray Train (``trainer.launch``) every worker
actor calls it through :func:`train_loop_per_worker` with a :class:`RayContext`; with world
size 1 it also runs alone in this process with a :class:`LocalContext` (``--local``, tests).

One epoch = this rank's share of the training clips (``ClipSampler``: a (seed, epoch)
permutation, every world_size-th clip, so every clip is seen once per epoch across ranks),
read straight from the memory-mapped store by DataLoader workers, with fresh augmentation
draws. The model is wrapped in DistributedDataParallel when the world has more than one
rank: gradients are averaged across ranks every step. Then the validation loss (each rank
scores its share, the sums are all-reduced), and a checkpoint reported by rank 0 (every
rank reports: the report is a barrier).

Resuming: the checkpoint Ray hands back after a failure, else the newest valid one in the
run directory; broken ones are skipped with a message (see ``trainer.checkpoint``). The
state holds model, optimizer, scheduler, epoch, step and every rank's torch RNG state, so a
resumed deterministic run ends with the weights of an uninterrupted one.

The run directory may be a ``pyarrow.fs`` URI (``s3://bucket/runs/gru``): checkpoints go there
(uploaded), while rank 0 appends metrics.jsonl and TensorBoard files in a local working folder
(:func:`trainer.checkpoint.work_dir`) and copies them to the run directory after every epoch;
a (re)start first takes the run directory's metrics.jsonl, so its history carries on.
"""

from __future__ import annotations

import contextlib
import copy
import json
import logging
import math
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import pyarrow.fs as pafs
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader

from core.loss import consistency_loss, normalise_frames, pose_loss
from core.model import build_model
from core.store import ClipDataset, ClipSampler, ClipSpec, ClipStore
from core.store.clips import collate_clips, target_stats
from trainer import checkpoint as ckpt
from trainer import precision
from trainer.config import TrainConfig, config_from_dict, config_to_dict

FAULT_ENV = "POSECONVGRU_FAULT"
"""Fault injection for the recovery tests: ``rank=R,epoch=E,step=S`` kills rank R (SIGKILL) at
that step, once per run directory."""


# ------------------------------------------------------------------------------------------
# Where a rank runs: alone, or as a Ray Train worker


class LocalContext:
    """World size 1 in this process: checkpoints go straight into the run directory (moved
    there, or uploaded state.pt first, meta.json last where it is a URI)."""

    rank = local_rank = 0
    world_size = 1

    def __init__(self, run_dir: str | Path):
        self.run_dir = run_dir if ckpt.is_uri(run_dir) else Path(run_dir)

    def resume_candidate(self) -> ckpt.Location | None:
        return None

    def report(
        self, metrics: dict, directory: Path | None, name: str, validate: bool = False
    ) -> None:
        if directory is None:
            return
        if isinstance(self.run_dir, str):
            ckpt.upload(directory, ckpt.join(self.run_dir, name))
            return
        final = self.run_dir / name
        if final.exists():
            shutil.rmtree(final)
        shutil.move(str(directory), final)


class RayContext:
    """A Ray Train worker: rank and world from ``ray.train.get_context()``, checkpoints and
    metrics through ``ray.train.report`` (Ray persists them under RUN_DIR/epoch_NNNN)."""

    def __init__(self):
        import ray.train

        self.train = ray.train
        c = ray.train.get_context()
        self.rank, self.world_size = c.get_world_rank(), c.get_world_size()
        self.local_rank = c.get_local_rank()

    def resume_candidate(self) -> ckpt.Location | None:
        c = self.train.get_checkpoint()
        if c is None:
            return None
        if isinstance(c.filesystem, pafs.LocalFileSystem):
            return Path(c.path)
        # On object storage: Ray's own filesystem (its credentials, endpoint); ckpt.load
        # fetches state.pt alone, verifies it and deletes the download.
        return c.filesystem, c.path

    def report(
        self, metrics: dict, directory: Path | None, name: str, validate: bool = False
    ) -> None:
        c = self.train.Checkpoint.from_directory(str(directory)) if directory else None
        # validate: the driver's ValidationConfig scores this checkpoint in a Ray task of its
        # own while training goes on (the eval service during training).
        self.train.report(
            metrics, checkpoint=c, checkpoint_dir_name=name, validation=validate and c is not None
        )


def train_loop_per_worker(config: dict) -> None:
    """Ray Train's entry: ``config = {"config": <resolved TrainConfig as a dict>, "env": {..}}``."""
    os.environ.update(config.get("env", {}))
    # Ray Train logs two INFO lines per rank per report ("Reporting training result ...",
    # "Checkpoint successfully created ..."); metrics.jsonl and the epoch line already say it.
    # Its worker-side loggers are named by module and by file path (Ray 2.61).
    for name in list(logging.root.manager.loggerDict):
        if name.startswith("ray.train") or "ray/train" in name:
            logging.getLogger(name).setLevel(logging.WARNING)
    run(config_from_dict(config["config"]), RayContext())


# ------------------------------------------------------------------------------------------
# Data


def make_datasets(cfg: TrainConfig, store: ClipStore) -> tuple[ClipDataset, ClipDataset | None]:
    camera = cfg.model.camera  # every frame is resampled into the model's canonical camera
    d = cfg.data
    train_spec = ClipSpec(
        d.clip_length, d.clip_stride, d.max_skip, d.hflip_prob, d.tflip_prob, camera
    )
    val_spec = ClipSpec(d.clip_length, d.clip_stride, 1, 0.0, 0.0, camera)
    cache = int(d.cache_mb * 2**20)
    train = ClipDataset(store, d.train_sequences, train_spec, seed=cfg.seed, cache_bytes=cache)
    val = ClipDataset(store, d.val_sequences, val_spec, seed=cfg.seed) if d.val_sequences else None
    return train, val


def _loader(
    ds: ClipDataset,
    sampler,
    batch_size: int,
    workers: int,
    pin: bool = False,
    persistent: bool = False,
) -> DataLoader:
    return DataLoader(
        ds,
        batch_size=batch_size,
        sampler=sampler,
        num_workers=workers,
        collate_fn=collate_clips,
        # Persistent (the training loader): workers keep their open shards, remote files and
        # page cache from epoch to epoch instead of starting cold; the sampler hands them the
        # epoch with every index (ClipSampler(with_epoch=True)), since their dataset copies
        # never see set_epoch.
        persistent_workers=persistent and workers > 0,
        pin_memory=pin,  # on a GPU, batches in page-locked memory: the copy overlaps compute
    )


# ------------------------------------------------------------------------------------------
# Loss, validation


def _loss(model, frames, poses, cfg: TrainConfig):
    # With target normalisation each component's error counts in units of its spread.
    scale = torch.tensor(cfg.model.pose_std) if cfg.optim.normalise_targets else None
    if cfg.model.consistency:
        return consistency_loss(model, frames, poses, cfg.optim.beta, cfg.optim.beta_reverse, scale)
    pred, _ = model(frames)
    return pose_loss(pred, poses, cfg.optim.beta, scale)


def make_optimizer(model: torch.nn.Module, cfg: TrainConfig) -> torch.optim.Optimizer:
    """Adam / AMSGrad (the paper's) over the model's parameters as one fused kernel per step
    (``fused=True``: the whole update in one pass over all tensors, where the per-tensor loop
    was ~15 % of a step at the demo's width); the update rule is torch's own either way."""
    return torch.optim.Adam(
        model.parameters(),
        lr=cfg.optim.lr,
        amsgrad=cfg.optim.amsgrad,
        weight_decay=cfg.optim.weight_decay,
        fused=True,
    )


def lr_factor(cfg: TrainConfig, epoch: int, i: int, steps_per_epoch: int) -> float:
    """The learning rate of step ``i`` of ``epoch``, as a fraction of ``optim.lr``: a pure
    function of the position in the run, so every rank (and a resumed run) steps at the same
    rate without a scheduler state to carry (the rank with one step fewer included)."""
    o = cfg.optim
    done = epoch * steps_per_epoch + i
    warm = min(1.0, (done + 1) / o.warmup_steps) if o.warmup_steps > 0 else 1.0
    if o.schedule == "cosine":  # over the steps after the warm-up
        span = max(cfg.epochs * steps_per_epoch - 1 - o.warmup_steps, 1)
        c = 0.5 * (1 + math.cos(math.pi * min(max(done - o.warmup_steps, 0) / span, 1.0)))
        return warm * (o.min_lr_ratio + (1 - o.min_lr_ratio) * c)
    return warm * o.lr_decay_gamma ** (epoch // max(o.lr_decay_every, 1))


class WeightAverage:
    """Exponential moving average of a model's parameters (``optim.ema_decay``), the weights
    that are validated and saved for evaluation. The decay ramps up as ``(1 + n) / (10 + n)``
    over the first updates, so the average does not start dominated by the random init."""

    def __init__(self, model: torch.nn.Module, decay: float):
        self.decay = decay
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.updates = 0

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        d = min(self.decay, (1 + self.updates) / (10 + self.updates))
        self.updates += 1
        torch._foreach_lerp_(
            list(self.model.parameters()), [p.detach() for p in model.parameters()], 1 - d
        )

    def state_dict(self) -> dict:
        return {"updates": self.updates}

    def load_state_dict(self, state: dict) -> None:
        self.updates = int(state["updates"])


def _zero_motion(frames, state=None):
    """The zero-motion baseline as a model: no motion between any two frames."""
    b, t = frames.shape[:2]
    return frames.new_zeros(b, t - 1, 6), None


def _all_sum(values: list[float], device) -> list[float]:
    t = torch.tensor(values, dtype=torch.float64, device=device)
    if dist.is_available() and dist.is_initialized():
        dist.all_reduce(t)
    return t.tolist()


@torch.no_grad()
def evaluate_loss(model, ds: ClipDataset, cfg: TrainConfig, rank=0, world=1, device="cpu"):
    """Mean validation loss over every clip (ranks score their shares; sums all-reduced), and
    the zero-motion baseline's loss on the same clips."""
    model.eval()
    sums = [0.0, 0.0, 0.0, 0.0, 0.0]  # loss, trans, rot, zero motion, clips
    sampler = ClipSampler(len(ds), rank, world, shuffle=False)
    for batch in _loader(ds, sampler, cfg.optim.batch_size, cfg.data.num_workers):
        frames = normalise_frames(batch["frames"].to(device))
        poses = batch["poses"].to(device)
        with _autocast(cfg, device):
            total, trans, rot = _loss(model, frames, poses, cfg)
            zero, _, _ = _loss(_zero_motion, frames, poses, cfg)  # same loss, both directions
        k = len(batch["sequence"])
        for i, v in enumerate((total, trans, rot, zero)):
            sums[i] += float(v) * k
        sums[4] += k
    loss, trans, rot, zero, n = _all_sum(sums, device)
    n = max(n, 1)
    return {
        "val_loss": loss / n,
        "val_trans": trans / n,
        "val_rot": rot / n,
        "val_zero_motion_loss": zero / n,
    }


def _autocast(cfg: TrainConfig, device):
    """bf16 autocast when the run trains in bf16 (``cfg.runtime.precision``, resolved by
    :func:`run` before anything computes), else nothing."""
    dev = torch.device(device).type
    return torch.autocast(dev, dtype=torch.bfloat16, enabled=cfg.runtime.precision == "bf16")


# ------------------------------------------------------------------------------------------
# Observability (rank 0)


class RunLog:
    """metrics.jsonl (one JSON object per line: "start", "step", "epoch" records) and
    TensorBoard event files under RUN_DIR/tensorboard (``run_dir``: the local working folder
    when the run directory is a URI; ``ckpt.publish`` copies :attr:`FILES` there)."""

    FILES = ["metrics.jsonl", "tensorboard"]

    def __init__(self, run_dir: Path, enabled: bool):
        self.enabled = enabled
        self.path = run_dir / "metrics.jsonl"
        self.tb = None
        if enabled:
            from tensorboardX import SummaryWriter

            self.tb = SummaryWriter(str(run_dir / "tensorboard"))

    def write(self, record: dict, step: int | None = None) -> None:
        if not self.enabled:
            return
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(json.dumps(record) + "\n")
        if self.tb is not None and step is not None:
            kind = record["kind"]
            for k, v in record.items():
                if isinstance(v, (int, float)) and k not in ("epoch", "step"):
                    self.tb.add_scalar(f"{kind}/{k}", v, step)
            self.tb.flush()

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()

    @staticmethod
    def pull(run_dir: str, work: Path) -> None:
        """Start ``work`` from the run directory's metrics.jsonl (a resume elsewhere keeps the
        history); local files of an earlier run there are dropped, the run directory's copy
        being the one that counts."""
        work.mkdir(parents=True, exist_ok=True)
        for n in RunLog.FILES:
            p = work / n
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
        ckpt.download(ckpt.join(run_dir, "metrics.jsonl"), work / "metrics.jsonl")


# ------------------------------------------------------------------------------------------
# The rank's job


def _device(cfg: TrainConfig, ctx) -> torch.device:
    if cfg.scaling.use_gpu and torch.cuda.is_available():
        torch.cuda.set_device(ctx.local_rank)
        return torch.device("cuda", ctx.local_rank)
    return torch.device("cpu")


def _resume_state(ctx, run_dir: ckpt.Location, log) -> tuple[ckpt.Location, dict] | None:
    """The checkpoint to continue from: Ray's (after a worker failure), else the newest valid
    one in the run directory; a broken one is named and the one before it used."""
    cand = ctx.resume_candidate()
    if cand is not None:
        try:
            return cand, ckpt.load(cand)
        except ckpt.CheckpointError as exc:
            log(f"trainer: checkpoint from Ray refused: {exc}; looking for an older one")
    return ckpt.newest_valid(run_dir, log=log)


def apply_retention(cfg: TrainConfig, log=print) -> list[int]:
    """Prune the run's checkpoints to ``checkpoint.keep`` newest plus the best ones (see
    ``trainer.checkpoint.retained``), asking the eval database (``eval.db``) for its scores and
    what it has not scored yet. Rank 0 calls it after every epoch, the driver once more after
    ``fit()`` (when every scoring task is done); Ray's own ``num_to_keep`` is off, as it knows
    only the newest."""
    run_dir: ckpt.Location = cfg.run_dir if ckpt.is_uri(cfg.run_dir) else Path(cfg.run_dir)
    scores = settled = None
    if cfg.eval.db:
        from core.evaldb import EvalDB  # the eval service's verdicts, read only

        db = EvalDB(cfg.eval.db)
        try:
            scores, settled = db.retention(ckpt.name(run_dir))
        finally:
            db.close()
    gone = ckpt.prune(run_dir, cfg.checkpoint.keep, scores, settled, log)
    if gone:
        log(f"trainer: pruned checkpoints of epoch(s) {', '.join(map(str, gone))}")
    return gone


def _maybe_fault(run_dir: ckpt.Location, rank: int, epoch: int, step: int) -> None:
    spec = os.environ.get(FAULT_ENV)
    if not spec:
        return
    want = dict(kv.split("=") for kv in spec.split(","))
    if (int(want["rank"]), int(want["epoch"]), int(want["step"])) == (rank, epoch, step):
        marker = ckpt.join(run_dir, ".fault-injected")
        if not ckpt.exists(marker):
            ckpt.write_text(marker, spec)
            os.kill(os.getpid(), 9)


def run(cfg: TrainConfig, ctx, log=print) -> torch.nn.Module:
    """Train ``cfg.epochs`` epochs as rank ``ctx.rank`` of ``ctx.world_size``; returns the
    (unwrapped) model. Rank 0 writes metrics.jsonl, TensorBoard files and checkpoints."""
    rank, world = ctx.rank, ctx.world_size
    remote = ckpt.is_uri(cfg.run_dir)
    run_dir: ckpt.Location = cfg.run_dir if remote else Path(cfg.run_dir)
    # Rank 0's growing files (metrics, TensorBoard, checkpoints being written) live here.
    work = ckpt.work_dir(run_dir)
    if not remote:
        run_dir.mkdir(parents=True, exist_ok=True)
    elif rank == 0:
        RunLog.pull(cfg.run_dir, work)
    say = log if rank == 0 else (lambda s: None)
    device = _device(cfg, ctx)
    threads_before = torch.get_num_threads()
    if cfg.runtime.threads > 0:
        torch.set_num_threads(cfg.runtime.threads)
    torch.manual_seed(cfg.seed)  # same initial weights on every rank (DDP broadcasts anyway)

    store = ClipStore.open(cfg.data.store)
    train_ds, val_ds = make_datasets(cfg, store)
    if len(train_ds) < world:
        raise ValueError(f"{len(train_ds)} training clips cannot feed {world} workers")
    if cfg.optim.normalise_targets:
        # Exact moments of the training targets: the same on every rank, recomputed on resume.
        cfg.model.pose_mean, cfg.model.pose_std = target_stats(train_ds)
        say(
            "trainer: target normalisation (tx ty tz m, rx ry rz rad): mean "
            + " ".join(f"{v:.4g}" for v in cfg.model.pose_mean)
            + ", std "
            + " ".join(f"{v:.4g}" for v in cfg.model.pose_std)
        )
    # "auto" becomes what this machine trains in, written into the config (config.toml and
    # every checkpoint say it); validation and the eval service read the same.
    cfg.runtime.precision, why = precision.resolve(cfg.runtime.precision, device, cfg.runtime.bf16)
    cfg.runtime.bf16 = False
    say(f"trainer: precision {cfg.runtime.precision} ({why})")
    model = build_model(cfg.model).to(device)
    if cfg.runtime.channels_last or (cfg.runtime.precision == "bf16" and device.type == "cpu"):
        model = model.to(memory_format=torch.channels_last)
    opt = make_optimizer(model, cfg)
    ema = WeightAverage(model, cfg.optim.ema_decay) if cfg.optim.ema_decay > 0 else None

    start_epoch, step = 0, 0
    resumed = _resume_state(ctx, run_dir, say)
    if resumed is not None:
        where, state = resumed
        # With weight averaging, "model" holds the average (what is evaluated and exported)
        # and "train_model" the weights the optimizer was stepping.
        model.load_state_dict(state.get("train_model", state["model"]))
        if ema is not None:
            ema.model.load_state_dict(state["model"])
            ema.load_state_dict(state.get("ema", {"updates": 0}))
        opt.load_state_dict(state["optimizer"])
        start_epoch, step = int(state["epoch"]) + 1, int(state["step"])
        rng = state["rng"]
        torch.set_rng_state(rng[rank] if rank < len(rng) else rng[0])
        say(f"trainer: resuming after epoch {state['epoch']} from {ckpt.describe(where)}")
    elif cfg.init_from:
        names = ckpt.encoder_weights(model, cfg.init_from)
        if ema is not None:
            ema.model.load_state_dict(model.state_dict())
        layers = sorted({n.rsplit(".", 1)[0] for n in names})
        say(
            f"trainer: initialised {len(names)} encoder tensors from {cfg.init_from} "
            f"({', '.join(layers)}); every other layer starts from Xavier init"
        )

    net = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None
        )
    if cfg.runtime.compile:
        net = torch.compile(net)

    if train_ds.cache.capacity > 0:
        t = time.perf_counter()
        n = train_ds.warm_cache()
        say(
            f"trainer: {n} training frames decoded into the model's camera and cached "
            f"({train_ds.cache.used / 2**20:.0f} MiB) in {time.perf_counter() - t:.1f} s"
        )
    sampler = ClipSampler(len(train_ds), rank, world, seed=cfg.seed, with_epoch=True)
    loader = _loader(
        train_ds,
        sampler,
        cfg.optim.batch_size,
        cfg.data.num_workers,
        device.type == "cuda",
        persistent=True,
    )
    # Rank 0 has the largest share: its step count is every rank's schedule length.
    steps_per_epoch = -(-len(range(0, len(train_ds), world)) // cfg.optim.batch_size)
    pairs_per_clip = (cfg.data.clip_length - 1) * (2 if cfg.model.consistency else 1)
    runlog = RunLog(work, rank == 0)
    runlog.write(
        {
            "kind": "start",
            "time": time.time(),
            "epochs": cfg.epochs,
            "start_epoch": start_epoch,
            "steps_per_epoch": steps_per_epoch,
            "world_size": world,
            "train_clips": len(train_ds),
            "val_clips": len(val_ds) if val_ds else 0,
        }
    )
    say(
        f"training {cfg.model.variant} (width {cfg.model.width}, {cfg.model.image_width}x"
        f"{cfg.model.image_height}) on {len(train_ds)} clips of {cfg.data.clip_length} frames "
        f"with {world} worker(s); validating on {len(val_ds) if val_ds else 0} clips"
    )
    for epoch in range(start_epoch, cfg.epochs):
        t0 = time.perf_counter()
        train_ds.set_epoch(epoch)
        sampler.set_epoch(epoch)
        net.train()
        sums = [0.0, 0.0, 0.0, 0.0]  # loss, trans, rot (clip-weighted), clips
        wait = 0.0
        # Shares differ by at most one clip, so one rank may run one step fewer: DDP's join
        # lets it shadow the others' all-reduces instead of hanging them.
        joined = (
            net.join()
            if isinstance(net, torch.nn.parallel.DistributedDataParallel)
            else contextlib.nullcontext()
        )
        with joined:
            it = iter(loader)
            i = 0
            while True:
                w0 = time.perf_counter()
                batch = next(it, None)
                wait += time.perf_counter() - w0
                if batch is None:
                    break
                _maybe_fault(run_dir, rank, epoch, i)
                s0 = time.perf_counter()
                frames = normalise_frames(batch["frames"].to(device, non_blocking=True))
                poses = batch["poses"].to(device, non_blocking=True)
                for g in opt.param_groups:
                    g["lr"] = cfg.optim.lr * lr_factor(cfg, epoch, i, steps_per_epoch)
                with _autocast(cfg, device):
                    total, trans, rot = _loss(net, frames, poses, cfg)
                opt.zero_grad(set_to_none=True)
                total.backward()
                if cfg.optim.grad_clip > 0:
                    torch.nn.utils.clip_grad_norm_(
                        model.parameters(), cfg.optim.grad_clip, foreach=True
                    )
                opt.step()
                if ema is not None:
                    ema.update(model)
                k = len(batch["sequence"])
                for j, v in enumerate((total, trans, rot)):
                    sums[j] += v.item() * k
                sums[3] += k
                step += 1
                i += 1
                if rank == 0 and step % cfg.runtime.log_every == 0:
                    dt = time.perf_counter() - s0
                    runlog.write(
                        {
                            "kind": "step",
                            "epoch": epoch,
                            "step": step,
                            "loss": total.item(),
                            "trans": trans.item(),
                            "rot": rot.item(),
                            "lr": opt.param_groups[0]["lr"],
                            "pairs_per_s_worker": k * pairs_per_clip / max(dt, 1e-9),
                        },
                        step,
                    )
        elapsed = time.perf_counter() - t0
        loss, trans, rot, clips, wait_all, time_all = _all_sum([*sums, wait, elapsed], device)
        record: dict[str, Any] = {
            "kind": "epoch",
            "epoch": epoch,
            "step": step,
            "train_loss": loss / max(clips, 1),
            "train_trans": trans / max(clips, 1),
            "train_rot": rot / max(clips, 1),
            "lr": opt.param_groups[0]["lr"],
            "clips": int(clips),
            "pairs_per_s": clips * pairs_per_clip / elapsed,
            "pairs_per_s_worker": clips * pairs_per_clip / elapsed / world,
            "data_wait_fraction": wait_all / max(time_all, 1e-9),
            "seconds": elapsed,
        }
        if val_ds is not None and len(val_ds):
            scored = ema.model if ema is not None else net
            record.update(evaluate_loss(scored, val_ds, cfg, rank, world, device))
        rng = [torch.get_rng_state()]
        if world > 1:
            gathered: list = [None] * world
            dist.all_gather_object(gathered, rng[0])
            rng = gathered
        tmp = None
        if rank == 0:
            runlog.write(record, step)
            tmp = Path(tempfile.mkdtemp(prefix="ckpt-", dir=work))
            state = {
                "model": (ema.model if ema is not None else model).state_dict(),
                "optimizer": opt.state_dict(),
                "scheduler": {"kind": cfg.optim.schedule},  # lr = lr_factor(epoch, step)
                "epoch": epoch,
                "step": step,
                "rng": rng,
                "config": config_to_dict(cfg),
            }
            if ema is not None:
                state["train_model"] = model.state_dict()
                state["ema"] = ema.state_dict()
            ckpt.save(tmp, state, {k: v for k, v in record.items() if k != "kind"})
        ctx.report(
            {k: v for k, v in record.items() if k != "kind"},
            tmp,
            ckpt.dir_name(epoch),
            validate=bool(cfg.eval.db),
        )
        if tmp is not None and tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)  # Ray copied it into place
        if rank == 0:
            apply_retention(cfg, log=lambda s: None)
        if remote and rank == 0:
            ckpt.publish(work, run_dir, RunLog.FILES)  # small files, whole each time
        val = (
            f"  val {record['val_loss']:.4f} (zero motion {record['val_zero_motion_loss']:.4f})"
            if "val_loss" in record
            else ""
        )
        say(
            f"epoch {epoch:3d}  train loss {record['train_loss']:.4f}{val}  "
            f"{record['pairs_per_s']:.1f} pairs/s  data wait {record['data_wait_fraction']:.0%}"
            f"  {elapsed:.1f} s"
        )
    runlog.close()
    if remote and rank == 0:
        ckpt.publish(work, run_dir, RunLog.FILES)  # a run of 0 epochs still leaves its start
    torch.set_num_threads(threads_before)  # a process that trains again gets its own count
    return model
