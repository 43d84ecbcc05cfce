"""Training checkpoints: one directory per epoch, verified before use.

Layout of ``RUN_DIR/epoch_NNNN/`` (Ray Train persists the directory under that name)::

    state.pt    torch.save of {model, optimizer, scheduler, epoch, step, rng, config}
    meta.json   {"format": 1, "epoch", "step", "sha256" of state.pt, "bytes", "metrics"}

``meta.json`` is written last, so a directory without it (a crash mid-write) is incomplete.
Loading checks the size and sha256 of ``state.pt`` first, then ``torch.load(weights_only=True)``:
a checkpoint from elsewhere can hold tensors and plain containers only, never code.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from pathlib import Path
from typing import Any

import torch

from core.errors import PoseConvGRUError

FORMAT = 1
STATE = "state.pt"
META = "meta.json"
NAME = re.compile(r"^epoch_(\d{4,})$")


class CheckpointError(PoseConvGRUError):
    """A checkpoint is missing, truncated, corrupt or not one of ours."""


def dir_name(epoch: int) -> str:
    return f"epoch_{epoch:04d}"


def _sha256(path: Path) -> tuple[str, int]:
    h, n = hashlib.sha256(), 0
    with open(path, "rb") as f:
        while block := f.read(1 << 22):
            h.update(block)
            n += len(block)
    return h.hexdigest(), n


def save(directory: str | Path, state: dict[str, Any], metrics: dict | None = None) -> Path:
    """Write ``state`` (must hold ``epoch`` and ``step``) into ``directory``; meta.json last."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    tmp = d / (STATE + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, d / STATE)
    digest, size = _sha256(d / STATE)
    meta = {
        "format": FORMAT,
        "epoch": int(state["epoch"]),
        "step": int(state["step"]),
        "sha256": digest,
        "bytes": size,
        "metrics": metrics or {},
    }
    (d / (META + ".tmp")).write_text(json.dumps(meta, indent=1))
    os.replace(d / (META + ".tmp"), d / META)
    return d


def read_meta(directory: str | Path) -> dict:
    d = Path(directory)
    try:
        meta = json.loads((d / META).read_text())
    except FileNotFoundError:
        raise CheckpointError(
            f"{d}: no {META}: the checkpoint is incomplete (written by a run that crashed?)"
        ) from None
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"{d / META}: unreadable ({exc})") from None
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{d}: checkpoint format {meta.get('format')!r}, expected {FORMAT}")
    return meta


def load(directory: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """The verified state of a checkpoint directory, or :class:`CheckpointError` saying why not."""
    d = Path(directory)
    meta = read_meta(d)
    path = d / STATE
    if not path.is_file():
        raise CheckpointError(f"{d}: {STATE} is missing")
    digest, size = _sha256(path)
    if size != meta["bytes"]:
        raise CheckpointError(
            f"{path}: {size} bytes, but the checkpoint was written with {meta['bytes']}: truncated"
        )
    if digest != meta["sha256"]:
        raise CheckpointError(f"{path}: sha256 does not match {META}: the file is corrupt")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # pickle/zip errors, or an object weights_only refuses
        raise CheckpointError(
            f"{path}: torch.load(weights_only=True) refused it ({type(exc).__name__}: {exc})"
        ) from None


def listed(run_dir: str | Path) -> list[Path]:
    """Checkpoint directories of a run, newest epoch first (complete or not)."""
    root = Path(run_dir)
    if not root.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in root.iterdir() if (m := NAME.match(p.name))]
    return [p for _, p in sorted(found, reverse=True)]


def newest_valid(run_dir: str | Path, log=print) -> tuple[Path, dict] | None:
    """(directory, state) of the newest checkpoint that loads; broken ones are named and
    skipped (a resume falls back to the one before)."""
    for d in listed(run_dir):
        try:
            return d, load(d)
        except CheckpointError as exc:
            log(f"trainer: skipping checkpoint {d.name}: {exc}")
    return None


def encoder_weights(model: torch.nn.Module, directory: str | Path) -> list[str]:
    """Load the encoder weights of checkpoint ``directory`` whose names and shapes match
    ``model``'s (the paper's onlyCNN -> PoseConvGRU initialisation); the names loaded."""
    state = load(directory)["model"]
    own = model.state_dict()
    take = {
        k: v
        for k, v in state.items()
        if k.startswith("encoder.") and k in own and own[k].shape == v.shape
    }
    if not take:
        raise CheckpointError(
            f"{directory}: no encoder weight matches this model (other width or architecture?)"
        )
    model.load_state_dict(take, strict=False)
    return sorted(take)
