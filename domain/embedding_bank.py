"""The embedding bank's format: z = E(o) for every dataset observation, for ABA's retrieval.

Computed by the policy (``services.policy.bank_builder``) in eval mode (center crop) with the
checkpoint's EMA weights; rows follow the dataset's frame order. Reading one needs only numpy.
Saved as ``<ckpt_dir>/embedding_bank.npz`` with arrays

* ``z`` (N, D) float32, D = ``config.embed_dim``;
* ``episode`` (N,) int32 trajectory id and ``step`` (N,) int32 index within it;
* ``proprio`` (N, 10) float32 raw proprioception and ``action`` (N, 10) float32 dataset action;
* ``meta``: a JSON string (task, dataset fingerprint, model sha256, obs_horizon, embed_dim).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from aba_domain.npz import load_npz, save_npz

BANK_FILE = "embedding_bank.npz"
_ARRAYS = ("z", "episode", "step", "proprio", "action")


class BankError(ValueError):
    """An embedding bank file is missing, malformed or belongs to another checkpoint."""


@dataclass
class EmbeddingBank:
    """In-memory bank; see the module docstring for the arrays."""

    z: np.ndarray
    episode: np.ndarray
    step: np.ndarray
    proprio: np.ndarray
    action: np.ndarray
    meta: dict[str, Any]

    def __len__(self) -> int:
        return int(self.z.shape[0])

    @property
    def embed_dim(self) -> int:
        return int(self.z.shape[1])

    @property
    def num_episodes(self) -> int:
        return int(self.episode.max()) + 1 if len(self) else 0

    def history(self, rows: np.ndarray | list[int], obs_horizon: int | None = None) -> np.ndarray:
        """Embedding histories ending at ``rows`` (M,) → ``(M, To, D)``, oldest first, padded at
        each episode's start by repeating its first embedding (the training convention)."""
        to = int(obs_horizon or self.meta["obs_horizon"])
        r = np.asarray(rows, dtype=np.int64)
        first_row = r - self.step[r]
        idx = np.maximum(r[:, None] - np.arange(to - 1, -1, -1)[None, :], first_row[:, None])
        return self.z[idx]

    def save(self, path: str | Path) -> Path:
        """Write ``path`` (.npz, uncompressed: the detector reads it at start-up) atomically."""
        arrays = {"z": self.z, "episode": self.episode, "step": self.step, "proprio": self.proprio, "action": self.action}
        return save_npz(path, arrays, self.meta, compress=False)


def load_bank(path: str | Path, expect_model_sha256: str | None = None) -> EmbeddingBank:
    """Read a bank; with ``expect_model_sha256``, check it was made by that checkpoint."""
    path, arrays, meta = load_npz(path, "embedding bank", BankError, _ARRAYS, default_name=BANK_FILE)
    bank = EmbeddingBank(meta=meta, **{k: arrays[k] for k in _ARRAYS})
    n = len(bank)
    if any(len(getattr(bank, k)) != n for k in ("episode", "step", "proprio", "action")):
        raise BankError(f"{path}: arrays have inconsistent lengths")
    if expect_model_sha256 is not None and meta.get("model_sha256") != expect_model_sha256:
        raise BankError(f"{path}: made by another checkpoint (model sha256 {meta.get('model_sha256')!r})")
    return bank
