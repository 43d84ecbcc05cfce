"""The training step and the training epoch: forward and loss under autocast, backward,
gradient clipping, the optimizer and weight-average updates, and the epoch's record.

Data parallel: the model is wrapped in DistributedDataParallel when the world has more than
one rank (``trainer.ddp``), so gradients are averaged across ranks in every backward.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import torch

from core.loss import consistency_loss, normalise_frames, pose_loss
from trainer import ddp
from trainer.config import TrainConfig
from trainer.rank import Rank
from trainer.schedule import set_lr

StepHook = Callable[[int, int, int], None]
"""Called as ``hook(rank, epoch, i)`` before step ``i`` of ``epoch`` (tests: the fault
injection of tests/test_trainer_ray.py kills a rank there); production runs install none."""


def loss(model, frames, poses, cfg: TrainConfig):
    """(total, translation, rotation) pose loss of ``model`` on a batch (with the reversed
    clip's added for the "-cons" variants)."""
    # With target normalisation each component's error counts in units of its spread.
    scale = torch.tensor(cfg.model.pose_std) if cfg.optim.normalise_targets else None
    if cfg.model.consistency:
        return consistency_loss(model, frames, poses, cfg.optim.beta, cfg.optim.beta_reverse, scale)
    pred, _ = model(frames)
    return pose_loss(pred, poses, cfg.optim.beta, scale)


def autocast(cfg: TrainConfig, device):
    """bf16 autocast when the run trains in bf16 (``cfg.runtime.precision``, resolved by
    :func:`trainer.rank.set_up` before anything computes), else nothing."""
    dev = torch.device(device).type
    return torch.autocast(dev, dtype=torch.bfloat16, enabled=cfg.runtime.precision == "bf16")


def train_step(r: Rank, batch: dict, epoch: int, i: int):
    """One optimizer step on ``batch`` (step ``i`` of ``epoch``); returns the batch's loss
    tensors (total, translation, rotation)."""
    cfg, device = r.cfg, r.device
    frames = normalise_frames(batch["frames"].to(device, non_blocking=True))
    poses = batch["poses"].to(device, non_blocking=True)
    set_lr(r.opt, cfg, epoch, i, r.steps_per_epoch)
    with autocast(cfg, device):
        total, trans, rot = loss(r.net, frames, poses, cfg)
    r.opt.zero_grad(set_to_none=True)
    total.backward()
    if cfg.optim.grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(r.model.parameters(), cfg.optim.grad_clip, foreach=True)
    r.opt.step()
    if r.ema is not None:
        r.ema.update(r.model)
    return total, trans, rot


def _step_record(r: Rank, epoch: int, losses, clips: int, seconds: float) -> dict:
    total, trans, rot = losses
    return {
        "kind": "step",
        "epoch": epoch,
        "step": r.step,
        "loss": total.item(),
        "trans": trans.item(),
        "rot": rot.item(),
        "lr": r.opt.param_groups[0]["lr"],
        "pairs_per_s_worker": clips * r.pairs_per_clip / max(seconds, 1e-9),
    }


def train_epoch(r: Rank, epoch: int, on_step: StepHook | None = None) -> dict[str, Any]:
    """Train one epoch on this rank's share; returns the "epoch" record: clip-weighted mean
    losses and throughput summed over the ranks (rank 0 writes a "step" record every
    ``runtime.log_every`` steps)."""
    t0 = time.perf_counter()
    r.train_ds.set_epoch(epoch)
    r.sampler.set_epoch(epoch)
    r.net.train()
    sums = [0.0, 0.0, 0.0, 0.0]  # loss, trans, rot (clip-weighted), clips
    wait = 0.0
    with ddp.joined(r.net):
        it = iter(r.loader)
        i = 0
        while True:
            w0 = time.perf_counter()
            batch = next(it, None)
            wait += time.perf_counter() - w0
            if batch is None:
                break
            if on_step is not None:
                on_step(r.rank, epoch, i)
            s0 = time.perf_counter()
            losses = train_step(r, batch, epoch, i)
            k = len(batch["sequence"])
            for j, v in enumerate(losses):
                sums[j] += v.item() * k
            sums[3] += k
            r.step += 1
            i += 1
            if r.rank == 0 and r.step % r.cfg.runtime.log_every == 0:
                dt = time.perf_counter() - s0
                r.runlog.write(_step_record(r, epoch, losses, k, dt), r.step)
    elapsed = time.perf_counter() - t0
    return _epoch_record(r, epoch, sums, wait, elapsed)


def _epoch_record(r: Rank, epoch: int, sums: list[float], wait: float, elapsed: float) -> dict:
    loss_sum, trans, rot, clips, wait_all, time_all = ddp.all_sum([*sums, wait, elapsed], r.device)
    pairs = clips * r.pairs_per_clip
    return {
        "kind": "epoch",
        "epoch": epoch,
        "step": r.step,
        "train_loss": loss_sum / max(clips, 1),
        "train_trans": trans / max(clips, 1),
        "train_rot": rot / max(clips, 1),
        "lr": r.opt.param_groups[0]["lr"],
        "clips": int(clips),
        "pairs_per_s": pairs / elapsed,
        "pairs_per_s_worker": pairs / elapsed / r.world,
        "data_wait_fraction": wait_all / max(time_all, 1e-9),
        "seconds": elapsed,
    }
