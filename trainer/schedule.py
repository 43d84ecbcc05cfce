"""The optimizer and its learning-rate schedule: warm-up, then step decay or cosine, a pure
function of the position in the run (epoch, step of the epoch), so that no scheduler state
needs checkpointing."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:  # only torch at run time: bench/train_gpu.py imports this on a bare GPU python
    from trainer.config import OptimConfig, TrainConfig


def make_optimizer(model: torch.nn.Module, optim: OptimConfig) -> torch.optim.Optimizer:
    """Adam / AMSGrad (the paper's) over the model's parameters as one fused kernel per step
    (``fused=True``: the whole update in one pass over all tensors, where the per-tensor loop
    was ~15 % of a step at the demo's width); the update rule is torch's own either way.
    ``optim``: the config's ``[optim]`` table (``lr``, ``amsgrad``, ``weight_decay`` read)."""
    return torch.optim.Adam(
        model.parameters(),
        lr=optim.lr,
        amsgrad=optim.amsgrad,
        weight_decay=optim.weight_decay,
        fused=True,
    )


def steps_per_epoch(clips: int, world: int, batch_size: int) -> int:
    """Optimizer steps of one epoch: rank 0's, the largest share of ``clips`` (every
    ``world``-th clip), is every rank's schedule length."""
    return -(-len(range(0, clips, world)) // batch_size)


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


def set_lr(
    opt: torch.optim.Optimizer, cfg: TrainConfig, epoch: int, i: int, steps_per_epoch: int
) -> None:
    """Every parameter group at step ``i`` of ``epoch``'s rate: ``optim.lr`` x :func:`lr_factor`."""
    for g in opt.param_groups:
        g["lr"] = cfg.optim.lr * lr_factor(cfg, epoch, i, steps_per_epoch)
