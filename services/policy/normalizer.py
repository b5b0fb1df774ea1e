"""Min-max normaliser to [-1, 1] whose statistics live in module buffers (saved with the weights)."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

_EPS = 1e-6


class MinMaxNormalizer(nn.Module):
    """Per-dimension affine map ``x ∈ [min, max] → y ∈ [-1, 1]``.

    Buffers ``min`` and ``max`` have shape ``(dim,)`` and are part of ``state_dict``. A dimension
    whose range is below ``1e-6`` (constant in the data) is mapped to ``y = x - min`` (so its data
    value becomes 0) instead of being divided by ~0. Until :meth:`fit` is called the map is the
    identity (min = -1, max = 1).
    """

    min: torch.Tensor
    max: torch.Tensor

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim
        self.register_buffer("min", -torch.ones(dim))
        self.register_buffer("max", torch.ones(dim))

    @torch.no_grad()
    def fit(self, data: np.ndarray | torch.Tensor) -> MinMaxNormalizer:
        """Set the stats from ``data`` of shape ``(..., dim)``; returns ``self``."""
        x = torch.as_tensor(np.asarray(data), dtype=torch.float32).reshape(-1, self.dim)
        if x.shape[0] == 0:
            raise ValueError("MinMaxNormalizer.fit: empty data")
        if not torch.isfinite(x).all():
            raise ValueError("MinMaxNormalizer.fit: data contains NaN or inf")
        self.min.copy_(x.min(dim=0).values)
        self.max.copy_(x.max(dim=0).values)
        return self

    def _scale_offset(self) -> tuple[torch.Tensor, torch.Tensor]:
        rng = self.max - self.min
        ok = rng > _EPS
        scale = torch.where(ok, 2.0 / rng.clamp_min(_EPS), torch.ones_like(rng))
        offset = torch.where(ok, -1.0 - self.min * scale, -self.min)
        return scale, offset

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., dim)`` raw → ``(..., dim)`` in [-1, 1] on the data range."""
        scale, offset = self._scale_offset()
        return x * scale + offset

    def unnormalize(self, y: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`normalize`. A constant dimension returns its data value whatever
        ``y`` is: a sampled action must not wander off a value the data never left (e.g. a
        gripper that is always closed)."""
        scale, offset = self._scale_offset()
        constant = (self.max - self.min) <= _EPS
        return torch.where(constant, self.min.expand_as(y), (y - offset) / scale)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.normalize(x)

    def extra_repr(self) -> str:
        return f"dim={self.dim}"
