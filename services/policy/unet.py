"""1-D temporal U-Net with FiLM conditioning (after Chi et al., Diffusion Policy).

Denoises an action sequence ``(B, T, A)`` given the diffusion timestep and a global condition
vector (the flattened observation-embedding history plus the timestep embedding).
"""

from __future__ import annotations

import itertools
import math

import torch
from torch import nn


class SinusoidalPosEmb(nn.Module):
    """(B,) timesteps → (B, dim) sinusoidal features."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(torch.arange(half, device=t.device) * (-math.log(10000.0) / (half - 1)))
        args = t.float()[:, None] * freqs[None, :]
        return torch.cat([args.sin(), args.cos()], dim=-1)


class Conv1dBlock(nn.Sequential):
    """Conv1d → GroupNorm → Mish; (B, c_in, T) → (B, c_out, T)."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, n_groups: int) -> None:
        super().__init__(
            nn.Conv1d(c_in, c_out, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, c_out),
            nn.Mish(),
        )


class FiLMResBlock1d(nn.Module):
    """Two conv blocks; the condition sets a per-channel scale and bias after the first.

    x (B, c_in, T), cond (B, cond_dim) → (B, c_out, T).
    """

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel_size: int, n_groups: int) -> None:
        super().__init__()
        self.block1 = Conv1dBlock(c_in, c_out, kernel_size, n_groups)
        self.block2 = Conv1dBlock(c_out, c_out, kernel_size, n_groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()
        self.c_out = c_out

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h = self.block1(x)
        scale, bias = self.film(cond).reshape(-1, 2, self.c_out, 1).unbind(dim=1)
        h = self.block2(h * (1.0 + scale) + bias)
        return h + self.skip(x)


class ConditionalUnet1D(nn.Module):
    """Noise (or sample) predictor ε_θ(a_k, k, c).

    ``forward(sample (B, T, A), timestep (B,) or int, global_cond (B, C)) → (B, T, A)``.
    ``T`` must be divisible by ``2 ** (len(dims) - 1)``.
    """

    def __init__(
        self,
        input_dim: int,
        global_cond_dim: int,
        dims: tuple[int, ...] = (64, 128, 256),
        step_embed_dim: int = 64,
        kernel_size: int = 5,
        n_groups: int = 8,
    ) -> None:
        super().__init__()
        self.step_encoder = nn.Sequential(
            SinusoidalPosEmb(step_embed_dim),
            nn.Linear(step_embed_dim, 4 * step_embed_dim),
            nn.Mish(),
            nn.Linear(4 * step_embed_dim, step_embed_dim),
        )
        cond_dim = step_embed_dim + global_cond_dim
        chans = [input_dim, *dims]
        pairs = list(itertools.pairwise(chans))

        def res(ci: int, co: int) -> FiLMResBlock1d:
            return FiLMResBlock1d(ci, co, cond_dim, kernel_size, n_groups)

        self.down = nn.ModuleList()
        for i, (ci, co) in enumerate(pairs):
            last = i == len(pairs) - 1
            sample = nn.Identity() if last else nn.Conv1d(co, co, 3, 2, 1)
            self.down.append(nn.ModuleList([res(ci, co), res(co, co), sample]))
        self.mid = nn.ModuleList([res(dims[-1], dims[-1]), res(dims[-1], dims[-1])])
        self.up = nn.ModuleList()
        # As in diffusion_policy: every up level upsamples, and the finest skip is unused.
        for ci, co in reversed(pairs[1:]):
            self.up.append(nn.ModuleList([res(2 * co, ci), res(ci, ci), nn.ConvTranspose1d(ci, ci, 4, 2, 1)]))
        self.final = nn.Sequential(
            Conv1dBlock(dims[0], dims[0], kernel_size, n_groups), nn.Conv1d(dims[0], input_dim, 1)
        )

    def forward(
        self, sample: torch.Tensor, timestep: torch.Tensor | int, global_cond: torch.Tensor
    ) -> torch.Tensor:
        b = sample.shape[0]
        t = torch.as_tensor(timestep, device=sample.device)
        t = t.expand(b) if t.ndim == 0 else t
        cond = torch.cat([self.step_encoder(t), global_cond], dim=-1)
        x = sample.transpose(1, 2)  # (B, A, T)
        skips = []
        for r1, r2, downsample in self.down:
            x = r2(r1(x, cond), cond)
            skips.append(x)
            x = downsample(x)
        for r in self.mid:
            x = r(x, cond)
        for r1, r2, upsample in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = upsample(r2(r1(x, cond), cond))
        return self.final(x).transpose(1, 2)
