"""A rank's training state as a checkpoint: resuming from one (or initialising the encoder
from another run's), and saving one per epoch.

Resuming: the checkpoint Ray hands back after a failure, else the newest valid one in the
run directory; broken ones are skipped with a message (see ``trainer.checkpoint``). The
state holds model, optimizer, scheduler, epoch, step and every rank's torch RNG state, so a
resumed deterministic run ends with the weights of an uninterrupted one. With weight
averaging, "model" holds the average (what is evaluated and exported) and "train_model" the
weights the optimizer was stepping.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import torch

from trainer import checkpoint as ckpt
from trainer import ddp
from trainer.config import config_to_dict
from trainer.rank import Rank


def resume_state(ctx, run_dir: ckpt.Location, log) -> tuple[ckpt.Location, dict] | None:
    """The checkpoint to continue from: Ray's (after a worker failure), else the newest valid
    one in the run directory; a broken one is named and the one before it used."""
    cand = ctx.resume_candidate()
    if cand is not None:
        try:
            return cand, ckpt.load(cand)
        except ckpt.CheckpointError as exc:
            log(f"trainer: checkpoint from Ray refused: {exc}; looking for an older one")
    return ckpt.newest_valid(run_dir, log=log)


def resume(r: Rank) -> None:
    """Load the checkpoint to continue from into the rank's model, average, optimizer and
    RNG (setting ``r.start_epoch`` and ``r.step``); without one, ``init_from``'s encoder."""
    resumed = resume_state(r.ctx, r.run_dir, r.say)
    if resumed is not None:
        where, state = resumed
        r.model.load_state_dict(state.get("train_model", state["model"]))
        if r.ema is not None:
            r.ema.model.load_state_dict(state["model"])
            r.ema.load_state_dict(state.get("ema", {"updates": 0}))
        r.opt.load_state_dict(state["optimizer"])
        r.start_epoch, r.step = int(state["epoch"]) + 1, int(state["step"])
        rng = state["rng"]
        torch.set_rng_state(rng[r.rank] if r.rank < len(rng) else rng[0])
        r.say(f"trainer: resuming after epoch {state['epoch']} from {ckpt.describe(where)}")
    elif r.cfg.init_from:
        names = ckpt.encoder_weights(r.model, r.cfg.init_from)
        if r.ema is not None:
            r.ema.model.load_state_dict(r.model.state_dict())
        layers = sorted({n.rsplit(".", 1)[0] for n in names})
        r.say(
            f"trainer: initialised {len(names)} encoder tensors from {r.cfg.init_from} "
            f"({', '.join(layers)}); every other layer starts from Xavier init"
        )


def training_state(r: Rank, epoch: int, rng: list[torch.Tensor]) -> dict:
    """What a checkpoint holds after ``epoch`` (``rng``: every rank's RNG state)."""
    state = {
        "model": (r.ema.model if r.ema is not None else r.model).state_dict(),
        "optimizer": r.opt.state_dict(),
        "scheduler": {"kind": r.cfg.optim.schedule},  # lr = lr_factor(epoch, step)
        "epoch": epoch,
        "step": r.step,
        "rng": rng,
        "config": config_to_dict(r.cfg),
    }
    if r.ema is not None:
        state["train_model"] = r.model.state_dict()
        state["ema"] = r.ema.state_dict()
    return state


def checkpoint(r: Rank, epoch: int, record: dict) -> None:
    """Save the state after ``epoch`` (rank 0, in its working folder) and report it with the
    epoch's metrics through the rank's context (every rank reports: the report is a barrier);
    with ``eval.db`` the eval service scores it asynchronously (Ray Train's validation)."""
    rng = ddp.rng_states(r.world)
    metrics = {k: v for k, v in record.items() if k != "kind"}
    tmp = None
    if r.rank == 0:
        tmp = Path(tempfile.mkdtemp(prefix="ckpt-", dir=r.work))
        ckpt.save(tmp, training_state(r, epoch, rng), metrics)
    r.ctx.report(dict(metrics), tmp, ckpt.dir_name(epoch), validate=bool(r.cfg.eval.db))
    if tmp is not None and tmp.exists():
        shutil.rmtree(tmp, ignore_errors=True)  # Ray copied it into place
