"""``evaluate checkpoint``: run a trained model over whole store sequences and score them.

The model sees a sequence as consecutive windows of T frames (T = the run's
``data.clip_length``) that overlap by one frame, so every frame pair is predicted exactly once.
Recurrent state (``--state``):

* ``reset`` (default): every window starts from the zero state, as every training clip did;
* ``carry``: each window continues from the previous window's state (streaming over the whole
  sequence, which training never showed the model beyond T frames).

The relative poses are composed into a trajectory starting at the ground truth's first pose
(identity when the sequence has no poses), written as ``OUT/NAME.txt`` (KITTI format) and
scored with :func:`core.metrics.kitti_metrics` where the store has poses.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from core import geometry, metrics
from core.camera import canonical_frame
from core.loss import normalise_frames
from core.model import build_model
from core.store import ClipStore
from core.store.clips import sequence_camera
from core.store.slices import file_stem
from core.trajectory_io import write_kitti_poses
from deploy.evaluate.poses import SequenceScore
from trainer import checkpoint as ckpt
from trainer.config import TrainConfig, config_from_dict

STATES = ("reset", "carry")


def load_model(directory: ckpt.Location) -> tuple[torch.nn.Module, TrainConfig]:
    """The model of a checkpoint directory or URI (verified, weights only), in eval mode."""
    state = ckpt.load(directory)
    cfg = config_from_dict(state["config"])
    model = build_model(cfg.model)
    model.load_state_dict(state["model"])
    return model.eval(), cfg


@torch.no_grad()
def predict_sequence(
    model: torch.nn.Module, cfg: TrainConfig, store: ClipStore, sequence: str, state: str = "reset"
) -> np.ndarray:
    """(N-1, 4, 4) relative poses of every consecutive frame pair of a store sequence."""
    if state not in STATES:
        raise ValueError(f"state {state!r}: expected one of {STATES}")
    n = store.num_frames(sequence)
    src, dst = sequence_camera(store, sequence), cfg.model.camera
    T = cfg.data.clip_length
    rel = []
    hidden = None
    for start in range(0, n - 1, T - 1):
        idx = range(start, min(start + T, n))
        frames = [
            canonical_frame(store.image(sequence, p), src, dst, f"{store.uri} {sequence} {p}")
            for p in idx
        ]
        x = normalise_frames(torch.from_numpy(np.stack(frames))[None])
        pred, new_state = model(x, hidden if state == "carry" else None)
        hidden = new_state
        rel.append(pred[0].double().numpy())
    pose6 = np.concatenate(rel)
    return geometry.pose6_to_matrix(pose6)


def evaluate_checkpoint(
    directory: ckpt.Location,
    store_uri: str | None,
    sequences: list[str] | None,
    out_dir: str | Path,
    align: str = "none",
    state: str = "reset",
) -> list[SequenceScore]:
    """Trajectories of ``sequences`` (default: the run's validation and generalisation
    sequences) from the store at ``store_uri`` (None: the run's own), written under
    ``out_dir``, with their KITTI metrics; each score says its split (a sequence in the run's
    ``data.generalisation_sequences`` is ``"generalisation"``, any other ``"validation"``)."""
    model, cfg = load_model(directory)
    store = ClipStore.open(store_uri or cfg.data.store)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    scores = []
    held = set(cfg.data.generalisation_sequences)
    for name in sequences or cfg.data.val_sequences + cfg.data.generalisation_sequences:
        gt = store.poses(name)
        have_gt = bool(np.isfinite(gt).all())
        rel = predict_sequence(model, cfg, store, name, state)
        traj = geometry.compose(rel, gt[0] if have_gt else None)
        path = out / f"{file_stem(name)}.txt"
        write_kitti_poses(path, traj)
        result = metrics.kitti_metrics(gt, traj, align) if have_gt else None
        split = "generalisation" if name in held else "validation"
        scores.append(SequenceScore(name, result, len(traj), path=str(path), split=split))
    return scores
