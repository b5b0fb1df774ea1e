"""The torch policy (:class:`~.model.DiffusionPolicy`) behind the numpy methods that
:class:`~.exported.ExportedPolicy` has, so the runtime serves either the same way. Needs torch.

Shapes: as :mod:`.exported`.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch

from .checkpoint import load_policy


def seeded(seed: int) -> torch.Generator:
    """The policy's noise generator for a request's seed (its low 63 bits)."""
    return torch.Generator().manual_seed(int(seed) & 0x7FFF_FFFF_FFFF_FFFF)


class TorchPolicy:
    """One task's policy on torch (``device``), answering in numpy."""

    def __init__(self, ckpt: Path, task: str, device: str = "cpu", threads: int = 1) -> None:
        torch.set_num_threads(threads)
        self.policy, self.info = load_policy(ckpt, task=task, device=device)
        self.config = self.policy.config

    def encode(self, images: Mapping[str, np.ndarray], proprio: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return self.policy.encode(images, proprio).cpu().numpy().astype(np.float32)

    def encode_history(self, images: Mapping[str, np.ndarray], proprio: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return self.policy.encode_history(images, proprio).cpu().numpy().astype(np.float32)

    def act_from_embeddings(self, z_hist: np.ndarray, seed: int, shared_noise: bool = False) -> np.ndarray:
        c, z = self.config, np.asarray(z_hist, np.float32)
        noise = None
        if shared_noise:
            one = torch.randn((1, c.pred_horizon, c.action_dim), generator=seeded(seed))
            noise = one.expand(z.shape[0] if z.ndim == 3 else 1, -1, -1).contiguous()
        with torch.inference_mode():
            out = self.policy.act_from_embeddings(z, generator=seeded(seed), noise=noise)
        return out.cpu().numpy().astype(np.float32)
