"""The paper's pose loss: MSE on translation + beta * MSE on rotation (Euler angles).

For predictions and targets ``[B, N, 6]`` laid out (tx, ty, tz, rx, ry, rz), in metres and
radians, the loss is ``mean_pairs(|t - t_hat|^2) + beta * mean_pairs(|phi - phi_hat|^2)``:
squared norms summed over the three components and averaged over the B*N frame pairs, which is
the paper's ``1/(MN) sum ||P - P_hat||^2 + beta ||Phi - Phi_hat||^2``.
"""

from __future__ import annotations

import torch
from torch import Tensor


def pose_loss(pred: Tensor, target: Tensor, beta: float) -> tuple[Tensor, Tensor, Tensor]:
    """(total, translation part, rotation part before beta); all scalar tensors."""
    if pred.shape != target.shape or pred.shape[-1] != 6:
        raise ValueError(
            f"pose_loss needs matching [..., 6] tensors, got {pred.shape} and {target.shape}"
        )
    diff = (pred - target.to(pred.dtype)) ** 2
    trans = diff[..., :3].sum(-1).mean()
    rot = diff[..., 3:].sum(-1).mean()
    return trans + beta * rot, trans, rot


def normalise_frames(frames: Tensor) -> Tensor:
    """uint8 frames [..., 3, H, W] -> float in [-0.5, 0.5], the model's expected input."""
    return frames.to(torch.float32).div_(255.0).sub_(0.5)
