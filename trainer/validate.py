"""The validation loss after each epoch: every validation clip scored by the validated
weights (the average where there is one), ranks scoring their shares, the sums all-reduced;
beside it the zero-motion baseline's loss on the same clips. (The KITTI metric of each
checkpoint is the eval service's, scored asynchronously: ``trainer.launch.validator``.)"""

from __future__ import annotations

import torch

from core.loss import normalise_frames
from core.store import ClipDataset, ClipSampler
from trainer import ddp
from trainer.config import TrainConfig
from trainer.data import loader
from trainer.rank import Rank
from trainer.steps import autocast, loss


def _zero_motion(frames, state=None):
    """The zero-motion baseline as a model: no motion between any two frames."""
    b, t = frames.shape[:2]
    return frames.new_zeros(b, t - 1, 6), None


@torch.no_grad()
def evaluate_loss(model, ds: ClipDataset, cfg: TrainConfig, rank=0, world=1, device="cpu"):
    """Mean validation loss over every clip (ranks score their shares; sums all-reduced), and
    the zero-motion baseline's loss on the same clips."""
    model.eval()
    sums = [0.0, 0.0, 0.0, 0.0, 0.0]  # loss, trans, rot, zero motion, clips
    sampler = ClipSampler(len(ds), rank, world, shuffle=False)
    for batch in loader(ds, sampler, cfg.optim.batch_size, cfg.data.num_workers):
        frames = normalise_frames(batch["frames"].to(device))
        poses = batch["poses"].to(device)
        with autocast(cfg, device):
            total, trans, rot = loss(model, frames, poses, cfg)
            zero, _, _ = loss(_zero_motion, frames, poses, cfg)  # same loss, both directions
        k = len(batch["sequence"])
        for i, v in enumerate((total, trans, rot, zero)):
            sums[i] += float(v) * k
        sums[4] += k
    total, trans, rot, zero, n = ddp.all_sum(sums, device)
    n = max(n, 1)
    return {
        "val_loss": total / n,
        "val_trans": trans / n,
        "val_rot": rot / n,
        "val_zero_motion_loss": zero / n,
    }


def validation_loss(r: Rank) -> dict:
    """The epoch record's ``val_*`` entries ({} without validation clips)."""
    if r.val_ds is None or not len(r.val_ds):
        return {}
    return evaluate_loss(r.scored, r.val_ds, r.cfg, r.rank, r.world, r.device)
