"""Data parallel across ranks: the DistributedDataParallel wrapper, its join for uneven
shares, and the sums and states the ranks share (no-ops in a world of one)."""

from __future__ import annotations

import contextlib

import torch
import torch.distributed as dist

from trainer.config import TrainConfig


def wrap(model: torch.nn.Module, cfg: TrainConfig, device: torch.device, world: int):
    """What the steps call: ``model`` in DistributedDataParallel when the world has more than
    one rank (gradients averaged across ranks every step), compiled with
    ``runtime.compile``."""
    net = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None
        )
    if cfg.runtime.compile:
        # Static shapes: the batch is the same every step but an epoch's last; one more graph
        # for that one is cheaper than a dynamic-shape graph every step.
        net = torch.compile(net, dynamic=False)
    return net


def joined(net):
    """Shares differ by at most one clip, so one rank may run one step fewer: DDP's join lets
    it shadow the others' all-reduces instead of hanging them."""
    if isinstance(net, torch.nn.parallel.DistributedDataParallel):
        return net.join()
    return contextlib.nullcontext()


def all_sum(values: list[float], device) -> list[float]:
    """``values`` summed over the ranks (float64)."""
    t = torch.tensor(values, dtype=torch.float64, device=device)
    if dist.is_available() and dist.is_initialized():
        dist.all_reduce(t)
    return t.tolist()


def rng_states(world: int) -> list[torch.Tensor]:
    """Every rank's torch RNG state, in rank order (the checkpoint resumes each rank's)."""
    rng = [torch.get_rng_state()]
    if world > 1:
        gathered: list = [None] * world
        dist.all_gather_object(gathered, rng[0])
        rng = gathered
    return rng
