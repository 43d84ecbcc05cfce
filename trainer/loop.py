"""The training loop (single process in this release; Ray Train + DDP wraps it later).

One epoch = every training clip once, in a (seed, epoch) order, with fresh augmentation draws;
then the validation loss on the held-out sequences (no augmentation, eval mode) and a
checkpoint written atomically (temporary file, then rename) with the resolved config.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from core.loss import normalise_frames, pose_loss
from core.model import build_model
from core.store import ClipDataset, ClipSampler, ClipSpec, ClipStore
from core.store.clips import collate_clips
from trainer.config import TrainConfig, config_to_dict, save_config


def make_datasets(cfg: TrainConfig, store: ClipStore) -> tuple[ClipDataset, ClipDataset | None]:
    size = (cfg.model.image_width, cfg.model.image_height)
    d = cfg.data
    train_spec = ClipSpec(
        d.clip_length, d.clip_stride, d.max_skip, d.hflip_prob, d.tflip_prob, size
    )
    val_spec = ClipSpec(d.clip_length, d.clip_stride, 1, 0.0, 0.0, size)
    train = ClipDataset(store, d.train_sequences, train_spec, seed=cfg.seed)
    val = ClipDataset(store, d.val_sequences, val_spec, seed=cfg.seed) if d.val_sequences else None
    return train, val


def _loader(ds: ClipDataset, sampler, batch_size: int, workers: int) -> DataLoader:
    return DataLoader(
        ds,
        batch_size=batch_size,
        sampler=sampler,
        num_workers=workers,
        collate_fn=collate_clips,
        persistent_workers=False,
    )


@torch.no_grad()
def evaluate_loss(model, ds: ClipDataset, cfg: TrainConfig) -> dict[str, float]:
    """Mean validation loss over every clip, plus the zero-motion baseline's loss."""
    model.eval()
    sums = {"loss": 0.0, "trans": 0.0, "rot": 0.0, "zero_motion_loss": 0.0}
    n = 0
    loader = _loader(
        ds, ClipSampler(len(ds), shuffle=False), cfg.optim.batch_size, cfg.data.num_workers
    )
    for batch in loader:
        pred, _ = model(normalise_frames(batch["frames"]))
        total, trans, rot = pose_loss(pred, batch["poses"], cfg.optim.beta)
        zero, _, _ = pose_loss(torch.zeros_like(pred), batch["poses"], cfg.optim.beta)
        k = len(batch["sequence"])
        for key, v in (("loss", total), ("trans", trans), ("rot", rot), ("zero_motion_loss", zero)):
            sums[key] += float(v) * k
        n += k
    return {f"val_{k}": v / n for k, v in sums.items()}


def save_checkpoint(path: Path, **state) -> None:
    """torch.save to a temporary name, then rename: a crash never leaves a half checkpoint."""
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def train(cfg: TrainConfig, log: Callable[[str], None] = print) -> list[dict]:
    """Train ``cfg.epochs`` epochs in this process; returns one metrics dict per epoch."""
    torch.manual_seed(cfg.seed)
    run_dir = Path(cfg.run_dir)
    (run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
    save_config(cfg, run_dir / "config.toml")
    store = ClipStore.open(cfg.data.store)
    train_ds, val_ds = make_datasets(cfg, store)
    model = build_model(cfg.model)
    opt = torch.optim.Adam(
        model.parameters(),
        lr=cfg.optim.lr,
        amsgrad=cfg.optim.amsgrad,
        weight_decay=cfg.optim.weight_decay,
    )
    sched = torch.optim.lr_scheduler.StepLR(opt, cfg.optim.lr_decay_every, cfg.optim.lr_decay_gamma)
    sampler = ClipSampler(len(train_ds), seed=cfg.seed)
    loader = _loader(train_ds, sampler, cfg.optim.batch_size, cfg.data.num_workers)
    log(
        f"training {cfg.model.variant} (width {cfg.model.width}, "
        f"{cfg.model.image_width}x{cfg.model.image_height}) on {len(train_ds)} clips of "
        f"{cfg.data.clip_length} frames; validating on {len(val_ds) if val_ds else 0} clips"
    )
    history = []
    metrics_path = run_dir / "metrics.jsonl"
    for epoch in range(cfg.epochs):
        t0 = time.perf_counter()
        train_ds.set_epoch(epoch)
        sampler.set_epoch(epoch)
        model.train()
        sums, n = {"loss": 0.0, "trans": 0.0, "rot": 0.0}, 0
        for batch in loader:
            pred, _ = model(normalise_frames(batch["frames"]))
            total, trans, rot = pose_loss(pred, batch["poses"], cfg.optim.beta)
            opt.zero_grad(set_to_none=True)
            total.backward()
            opt.step()
            k = len(batch["sequence"])
            for key, v in (("loss", total), ("trans", trans), ("rot", rot)):
                sums[key] += v.item() * k
            n += k
        sched.step()
        record = {"epoch": epoch, **{f"train_{k}": v / max(n, 1) for k, v in sums.items()}}
        if val_ds is not None and len(val_ds):
            record.update(evaluate_loss(model, val_ds, cfg))
        record["lr"] = opt.param_groups[0]["lr"]
        record["seconds"] = time.perf_counter() - t0
        history.append(record)
        with open(metrics_path, "a", encoding="utf-8") as f:
            f.write(json.dumps(record) + "\n")
        save_checkpoint(
            run_dir / "checkpoints" / f"epoch_{epoch:04d}.pt",
            model=model.state_dict(),
            optimizer=opt.state_dict(),
            scheduler=sched.state_dict(),
            epoch=epoch,
            config=config_to_dict(cfg),
        )
        val = (
            f"  val {record['val_loss']:.4f} (zero motion {record['val_zero_motion_loss']:.4f})"
            if "val_loss" in record
            else ""
        )
        log(
            f"epoch {epoch:3d}  train loss {record['train_loss']:.4f}{val}  {record['seconds']:.1f} s"
        )
    return history
