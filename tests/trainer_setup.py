"""Tiny training runs shared by the trainer tests: a random store and a small config."""

from __future__ import annotations

import json
from pathlib import Path

from factories import make_store

from trainer.config import TrainConfig, load_config


def tiny_store(root: Path, moving: bool = False) -> Path:
    # 40 + 40 frames -> 38 clips of 3 (stride 2): two equal rank shares of 19.
    return make_store(root, {"a": 40, "b": 40, "v": 17}, width=72, height=72, moving=moving)


def tiny_config(store: Path, run_dir: Path, *extra: str) -> TrainConfig:
    overrides = [
        f"data.store={json.dumps(str(store))}",
        f"run_dir={json.dumps(str(run_dir))}",
        'data.train_sequences=["a", "b"]',
        'data.val_sequences=["v"]',
        "data.clip_length=3",
        "data.clip_stride=2",
        "data.num_workers=0",
        "data.max_skip=1",  # random frames: only the mean forward motion is learnable, so
        "data.hflip_prob=0.0",  # no augmentation that makes that mean zero
        "data.tflip_prob=0.0",
        "model.width=0.0625",
        "model.image_width=72",
        "model.image_height=72",
        "model.dropout=0.0",
        "optim.lr=1e-3",
        "optim.batch_size=4",
        "epochs=2",
        "runtime.log_every=1",
        # fp32 whatever the CPU: the equivalence tests (DDP against one process, resume against
        # an uninterrupted run) compare floats, and bf16's rounding depends on how the batch is
        # split. tests/test_step.py trains under "auto" on purpose.
        'runtime.precision="fp32"',
        *extra,
    ]
    return load_config(None, overrides)


def records(run_dir: Path, kind: str) -> list[dict]:
    from trainer.runlog import read_records  # skips a line a kill cut short and was blanked

    recs, _ = read_records(Path(run_dir) / "metrics.jsonl")
    return [r for r in recs if r["kind"] == kind]
