"""Exponential moving average of model weights with diffusion_policy's warm-up schedule."""

from __future__ import annotations

import copy

import torch
from torch import nn


def ema_decay(step: int, power: float = 0.75, inv_gamma: float = 1.0, max_decay: float = 0.9999) -> float:
    """Decay after ``step`` optimizer steps: ``1 - (1 + step / inv_gamma) ** -power``, in [0, max]."""
    value = 1.0 - (1.0 + step / inv_gamma) ** -power
    return max(0.0, min(value, max_decay))


class EMA:
    """Holds ``averaged``, an eval-mode copy of the model updated by :meth:`update`.

    Floating-point parameters and buffers are averaged; other buffers are copied.
    """

    def __init__(
        self, model: nn.Module, power: float = 0.75, inv_gamma: float = 1.0, max_decay: float = 0.9999
    ):
        self.averaged = copy.deepcopy(model).eval().requires_grad_(False)
        self.power, self.inv_gamma, self.max_decay = power, inv_gamma, max_decay
        self.num_updates = 0

    @torch.no_grad()
    def update(self, model: nn.Module) -> float:
        """Blend ``model`` into the average; returns the decay used."""
        decay = ema_decay(self.num_updates, self.power, self.inv_gamma, self.max_decay)
        src = model.state_dict()
        for name, avg in self.averaged.state_dict().items():
            new = src[name]
            if avg.dtype.is_floating_point:
                avg.mul_(decay).add_(new.detach(), alpha=1.0 - decay)
            else:
                avg.copy_(new)
        self.num_updates += 1
        return decay

    def state_dict(self) -> dict[str, object]:
        return {"averaged": self.averaged.state_dict(), "num_updates": self.num_updates}

    def load_state_dict(self, state: dict[str, object]) -> None:
        self.averaged.load_state_dict(state["averaged"])  # type: ignore[arg-type]
        self.num_updates = int(state["num_updates"])  # type: ignore[arg-type]
