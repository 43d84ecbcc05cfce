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
    """uint8 clips [B, T, H, W, 3] (as the clip dataset yields them) -> float [B, T, 3, H, W]
    in [-0.5, 0.5], the model's input. The channel move is done here, in one pass with the
    conversion, so loader workers only decode."""
    if frames.dtype != torch.uint8 or frames.shape[-1] != 3:
        raise ValueError(
            f"expected uint8 frames [..., H, W, 3], got {frames.dtype} {tuple(frames.shape)}"
        )
    out = torch.empty(frames.movedim(-1, -3).shape, dtype=torch.float32, device=frames.device)
    out.copy_(frames.movedim(-1, -3))
    return out.div_(255.0).sub_(0.5)
