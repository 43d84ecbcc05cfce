"""The per-worker training function: one rank of data-parallel PoseConvGRU training.

:func:`run` is the whole job of one rank, and reads as the recipe: set up, resume, then per
epoch train, validate, log, checkpoint and retain. Each step lives in the module it belongs
to: ``trainer.rank`` (set-up), ``trainer.snapshot`` (resume, checkpoint), ``trainer.steps``
(the step and the epoch), ``trainer.validate`` (validation loss), ``trainer.retention``,
``trainer.runlog`` (metrics.jsonl, TensorBoard, the console lines), with ``trainer.data``,
``trainer.schedule``, ``trainer.ema`` and ``trainer.ddp`` beneath them.

Under Ray Train (``trainer.launch``) every worker actor calls :func:`run` through
:func:`train_loop_per_worker` with a :class:`RayContext`; with world size 1 it also runs alone
in this process with a :class:`LocalContext` (``--local``, tests).

The run directory may be a ``pyarrow.fs`` URI (``s3://bucket/runs/gru``): checkpoints go there
(uploaded), while rank 0 appends metrics.jsonl and TensorBoard files in a local working folder
(:func:`trainer.checkpoint.work_dir`) and copies them to the run directory after every epoch;
a (re)start first takes the run directory's metrics.jsonl, so its history carries on.
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import pyarrow.fs as pafs
import torch

from trainer import checkpoint as ckpt
from trainer import snapshot
from trainer.config import TrainConfig, config_from_dict
from trainer.data import make_datasets
from trainer.rank import finish, set_up, start
from trainer.retention import apply_retention
from trainer.runlog import epoch_line
from trainer.schedule import lr_factor, make_optimizer
from trainer.steps import StepHook, train_epoch
from trainer.validate import validation_loss

# Importable from here as before (tests, bench/train.py): the pieces that moved out.
_resume_state = snapshot.resume_state
__all__ = [
    "LocalContext",
    "RayContext",
    "apply_retention",
    "lr_factor",
    "make_datasets",
    "make_optimizer",
    "run",
    "train_loop_per_worker",
]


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


def train_loop_per_worker(config: dict, on_step: StepHook | None = None) -> None:
    """Ray Train's entry: ``config = {"config": <resolved TrainConfig as a dict>,
    "ray_log_level": "WARNING" | "INFO"}``. ``on_step``: a test's step hook
    (:data:`trainer.steps.StepHook`), installed by a train function that wraps this one."""
    # Ray Train logs two INFO lines per rank per report ("Reporting training result ...",
    # "Checkpoint successfully created ..."); metrics.jsonl and the epoch line already say it.
    # Its worker-side loggers are named by module and by file path (Ray 2.61); the first
    # kind RunConfig's LoggingConfig filters too, the second only this does.
    level = getattr(logging, config.get("ray_log_level", "WARNING"))
    for name in list(logging.root.manager.loggerDict):
        if name.startswith("ray.train") or "ray/train" in name:
            logging.getLogger(name).setLevel(level)
    run(config_from_dict(config["config"]), RayContext(), on_step=on_step)


# ------------------------------------------------------------------------------------------
# The rank's job


def run(cfg: TrainConfig, ctx, log=print, on_step: StepHook | None = None) -> torch.nn.Module:
    """Train ``cfg.epochs`` epochs as rank ``ctx.rank`` of ``ctx.world_size``; returns the
    (unwrapped) model. Rank 0 writes metrics.jsonl, TensorBoard files and checkpoints and
    says one line per epoch. ``on_step``: a test's hook called before every step."""
    r = set_up(cfg, ctx, log)  # folders, device, seed, datasets, model, optimizer, average
    snapshot.resume(r)  # Ray's checkpoint or the run directory's newest; else init_from
    start(r)  # DDP, the loader (frame cache filled), the "start" record
    for epoch in range(r.start_epoch, cfg.epochs):
        record = train_epoch(r, epoch, on_step)
        record.update(validation_loss(r))
        r.runlog.write(record, r.step)  # rank 0: metrics.jsonl and TensorBoard
        snapshot.checkpoint(r, epoch, record)  # saved by rank 0, reported by every rank
        if r.rank == 0:
            apply_retention(cfg, log=lambda s: None)
        r.runlog.publish(r.run_dir)  # to a URI run directory, after every epoch
        r.say(epoch_line(record))
    finish(r)
    return r.model
