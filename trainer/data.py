"""A rank's clips: the training and validation datasets and the loaders that feed it.

One epoch = this rank's share of the training clips (``ClipSampler``: a (seed, epoch)
permutation, every world_size-th clip, so every clip is seen once per epoch across ranks),
read straight from the memory-mapped store by DataLoader workers, with fresh augmentation
draws. Every frame is resampled into the model's canonical camera (``cfg.model.camera``).
"""

from __future__ import annotations

import time

import torch
from torch.utils.data import DataLoader

from core.store import ClipDataset, ClipSampler, ClipStore
from core.store.clips import collate_clips, target_stats
from trainer import looks
from trainer.config import TrainConfig


def make_datasets(cfg: TrainConfig, store: ClipStore) -> tuple[ClipDataset, ClipDataset | None]:
    camera = cfg.model.camera  # every frame is resampled into the model's canonical camera
    d = cfg.data
    # validation clips: the same cut, every augmentation off
    train_spec, val_spec = d.clip_spec(camera), d.clip_spec(camera, augmented=False)
    cache = int(d.cache_mb * 2**20)
    train = ClipDataset(store, d.train_sequences, train_spec, seed=cfg.seed, cache_bytes=cache)
    val = ClipDataset(store, d.val_sequences, val_spec, seed=cfg.seed) if d.val_sequences else None
    return train, val


def open_datasets(cfg: TrainConfig, world: int, say) -> tuple[ClipDataset, ClipDataset | None]:
    """The run's datasets from ``data.store``; with ``optim.normalise_targets`` the exact
    moments of the training targets written into ``cfg.model`` (the same on every rank,
    recomputed on resume)."""
    store = ClipStore.open(cfg.data.store)
    d = cfg.data
    problem = looks.problem(store, d.train_sequences, d.val_sequences)
    if problem:  # (with data.val_unseen_looks, check_against_store refused it before this)
        say(f"trainer: warning: {problem}")
    elif looks.known(store, d.val_sequences):
        say("trainer: validation looks: none of them trained on")
    train_ds, val_ds = make_datasets(cfg, store)
    if len(train_ds) < world:
        raise ValueError(f"{len(train_ds)} training clips cannot feed {world} workers")
    if cfg.optim.normalise_targets:
        cfg.model.pose_mean, cfg.model.pose_std = target_stats(train_ds)
        say(
            "trainer: target normalisation (tx ty tz m, rx ry rz rad): mean "
            + " ".join(f"{v:.4g}" for v in cfg.model.pose_mean)
            + ", std "
            + " ".join(f"{v:.4g}" for v in cfg.model.pose_std)
        )
    return train_ds, val_ds


def loader(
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


def training_loader(
    cfg: TrainConfig, ds: ClipDataset, rank: int, world: int, device: torch.device, say
) -> tuple[ClipSampler, DataLoader]:
    """This rank's sampler and persistent loader of the training clips, after filling the
    frame cache (``data.cache_mb``) so that the first epoch already reads from it."""
    if ds.cache.capacity > 0:
        t = time.perf_counter()
        n = ds.warm_cache()
        say(
            f"trainer: {n} training frames decoded into the model's camera and cached "
            f"({ds.cache.used / 2**20:.0f} MiB) in {time.perf_counter() - t:.1f} s"
        )
    sampler = ClipSampler(len(ds), rank, world, seed=cfg.seed, with_epoch=True)
    pin = device.type == "cuda"
    return sampler, loader(
        ds, sampler, cfg.optim.batch_size, cfg.data.num_workers, pin, persistent=True
    )


def pairs_per_clip(cfg: TrainConfig) -> int:
    """Frame pairs one clip trains on (twice with the reversed-clip loss)."""
    return (cfg.data.clip_length - 1) * (2 if cfg.model.consistency else 1)
