"""The trained network as a one-frame-pair-at-a-time step with explicit recurrent state.

Training and ``evaluate checkpoint`` feed whole clips ``[B, T, 3, H, W]`` to the model. A log
that arrives frame by frame needs the same network as a *step*::

    pose6, *state = step(prev, cur, *state)

``prev`` and ``cur`` are two consecutive frames as ``uint8 [1, H, W, 3]`` RGB at the model's
input size (the caller only resizes; the uint8 -> ``x / 255 - 0.5`` normalisation and the
HWC -> CHW move happen inside, so an exported package needs nothing else from this project).
``state`` is one ``float32 [1, hidden, h, w]`` tensor per ConvGRU cell (zeros to start a
sequence); the step returns the cells' new states. ``pose6`` is ``float32 [1, 6]``: (dx, dy, dz)
in metres and Euler angles (rx, ry, rz) in radians of frame ``cur`` in the camera frame of
``prev`` (``core.geometry.pose6_to_matrix``). onlyCNN has no state: the step is
``pose6 = step(prev, cur)``.

The same :class:`StepModule` is what runs eagerly, what TorchScript scripts/traces and what the
ONNX exporter sees, so the three runtimes compute one graph. Stepping T-1 pairs from the zero
state equals one ``model(clip)`` call on the T frames (tested).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from core.model import OnlyCNN, PoseConvGRU


def _normalise(frame: Tensor) -> Tensor:
    """uint8 ``[1, H, W, 3]`` -> float ``[1, 3, H, W]`` in [-0.5, 0.5] (as ``normalise_frames``)."""
    return frame.permute(0, 3, 1, 2).to(torch.float32) / 255.0 - 0.5


class StepModule(nn.Module):
    """One pair step of a PoseConvGRU or onlyCNN (see the module docstring)."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        if not isinstance(model, (PoseConvGRU, OnlyCNN)):
            raise TypeError(f"expected PoseConvGRU or OnlyCNN, got {type(model).__name__}")
        self.encoder = model.encoder
        self.head = model.head
        self.recurrent = isinstance(model, PoseConvGRU)
        self.cells = model.gru.cells if self.recurrent else nn.ModuleList()
        self.state_shapes = state_shapes(model)

    def forward(self, prev: Tensor, cur: Tensor, *state: Tensor) -> tuple[Tensor, ...]:
        x = self.encoder(torch.cat([_normalise(prev), _normalise(cur)], dim=1))
        new_state = []
        for cell, h in zip(self.cells, state, strict=True):
            x = cell(x, h)
            new_state.append(x)
        return (self.head(x), *new_state)


def state_shapes(model: nn.Module) -> list[tuple[int, int, int, int]]:
    """Shapes of the step's state tensors (``[]`` for onlyCNN)."""
    if not isinstance(model, PoseConvGRU):
        return []
    fh, fw = model.config.feature_size
    return [(1, model.config.hidden_channels, fh, fw)] * model.config.gru_layers


def zero_state(model: nn.Module) -> list[Tensor]:
    """The zero state a sequence starts from."""
    return [torch.zeros(s) for s in state_shapes(model)]
