"""The paper's pose loss: MSE on translation + beta * MSE on rotation (Euler angles).

For predictions and targets ``[B, N, 6]`` laid out (tx, ty, tz, rx, ry, rz), in metres and
radians, the loss is ``mean_pairs(|t - t_hat|^2) + beta * mean_pairs(|phi - phi_hat|^2)``:
squared norms summed over the three components and averaged over the B*N frame pairs, which is
the paper's ``1/(MN) sum ||P - P_hat||^2 + beta ||Phi - Phi_hat||^2``.

With target normalisation (``scale``: the per-component standard deviation of the training
targets) every component's error is first divided by its spread, so each of the six counts by
how well it is predicted relative to how much it varies, instead of by a hand-set beta (a
per-pair rotation of ~0.01 rad against ~1 m of translation made beta = 0.9 ignore rotation).
"""

from __future__ import annotations

import torch
from torch import Tensor


def pose_loss(
    pred: Tensor, target: Tensor, beta: float, scale: Tensor | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """(total, translation part, rotation part before beta); all scalar tensors. ``scale``
    [6]: divide each component's error by it (target normalisation), else metres and radians."""
    if pred.shape != target.shape or pred.shape[-1] != 6:
        raise ValueError(
            f"pose_loss needs matching [..., 6] tensors, got {pred.shape} and {target.shape}"
        )
    # In fp32 whatever the network ran in (a bf16 autocast's prediction is bf16): the loss and
    # its gradient are where bf16's 8-bit mantissa would cost accuracy, and they are cheap.
    pred = pred.float()
    diff = pred - target.to(pred.dtype)
    if scale is not None:
        diff = diff / scale.to(diff)
    diff = diff**2
    trans = diff[..., :3].sum(-1).mean()
    rot = diff[..., 3:].sum(-1).mean()
    return trans + beta * rot, trans, rot


def consistency_loss(
    model, frames: Tensor, target: Tensor, beta1: float, beta2: float, scale: Tensor | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """The "-cons" loss of the paper (its eq. for PoseConvGRU-cons): the clip forward with
    ``beta1``, plus the same clip reversed in time with ``beta2``, whose targets are the pose of
    each frame relative to the *next frame of the reversed clip* (the earlier one in the
    original): ``reverse_relative`` of the forward targets. Both directions of every pair.

    ``frames`` [B, T, 3, H, W] float, ``target`` [B, T-1, 6]. Returns (total, translation part,
    rotation part), the parts averaged over both directions.
    """
    from core.geometry import reverse_relative_pose6_torch

    pred_f, _ = model(frames)
    pred_b, _ = model(frames.flip(1))
    target_b = reverse_relative_pose6_torch(target.to(pred_f.dtype))
    fwd, t_f, r_f = pose_loss(pred_f, target, beta1, scale)
    bwd, t_b, r_b = pose_loss(pred_b, target_b, beta2, scale)
    return fwd + bwd, (t_f + t_b) / 2, (r_f + r_b) / 2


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
