"""The exponential moving average of a model's weights: what is validated, saved and exported."""

from __future__ import annotations

import copy

import torch


class WeightAverage:
    """Exponential moving average of a model's parameters (``optim.ema_decay``), the weights
    that are validated and saved for evaluation. The decay ramps up as ``(1 + n) / (10 + n)``
    over the first updates, so the average does not start dominated by the random init."""

    def __init__(self, model: torch.nn.Module, decay: float):
        self.decay = decay
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.updates = 0

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        d = min(self.decay, (1 + self.updates) / (10 + self.updates))
        self.updates += 1
        torch._foreach_lerp_(
            list(self.model.parameters()), [p.detach() for p in model.parameters()], 1 - d
        )

    def state_dict(self) -> dict:
        return {"updates": self.updates}

    def load_state_dict(self, state: dict) -> None:
        self.updates = int(state["updates"])
