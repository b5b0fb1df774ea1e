"""Embedding bank: z = E(o) for every dataset observation, for ABA's retrieval.

Computed in eval mode (center crop) with the checkpoint's EMA weights; rows follow the dataset's
frame order. Saved as ``<ckpt_dir>/embedding_bank.npz`` with arrays

* ``z`` (N, D) float32, D = ``config.embed_dim``;
* ``episode`` (N,) int32 trajectory id and ``step`` (N,) int32 index within it;
* ``proprio`` (N, 10) float32 raw proprioception and ``action`` (N, 10) float32 dataset action;
* ``meta``: a JSON string (task, dataset fingerprint, model sha256, obs_horizon, embed_dim).
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import torch

    from .dataset import ReplayData

# torch, the checkpoint and dataset loaders are imported where embeddings are computed: reading a
# bank (load_bank) needs only numpy, so the control loop and the detector need not load torch.

log = logging.getLogger(__name__)
BANK_FILE = "embedding_bank.npz"
_ARRAYS = ("z", "episode", "step", "proprio", "action", "meta")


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

    def rows_of_episode(self, episode: int) -> np.ndarray:
        """Row indices (ascending step) of one trajectory."""
        return np.flatnonzero(self.episode == episode)

    def history(self, rows: np.ndarray | list[int], obs_horizon: int | None = None) -> np.ndarray:
        """Embedding histories ending at ``rows`` (M,) → ``(M, To, D)``, oldest first, padded at
        each episode's start by repeating its first embedding (the training convention)."""
        to = int(obs_horizon or self.meta["obs_horizon"])
        r = np.asarray(rows, dtype=np.int64)
        first_row = r - self.step[r]
        idx = np.maximum(r[:, None] - np.arange(to - 1, -1, -1)[None, :], first_row[:, None])
        return self.z[idx]

    def save(self, path: str | Path) -> Path:
        """Write ``path`` (.npz, uncompressed) atomically."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(
            tmp,
            z=self.z,
            episode=self.episode,
            step=self.step,
            proprio=self.proprio,
            action=self.action,
            meta=np.array(json.dumps(self.meta)),
        )
        os.replace(tmp, path)
        return path


def load_bank(path: str | Path, expect_model_sha256: str | None = None) -> EmbeddingBank:
    """Read a bank; with ``expect_model_sha256``, check it was made by that checkpoint."""
    path = Path(path)
    if path.is_dir():
        path = path / BANK_FILE
    if not path.is_file():
        raise BankError(f"{path}: embedding bank not found")
    try:
        with np.load(path, allow_pickle=False) as f:
            missing = [k for k in _ARRAYS if k not in f.files]
            if missing:
                raise BankError(f"{path}: missing array(s) {missing}")
            arrays = {k: f[k] for k in _ARRAYS}
    except BankError:
        raise
    except Exception as exc:  # zipfile / ValueError on a damaged file
        raise BankError(f"{path}: unreadable ({exc})") from exc
    meta = json.loads(str(arrays.pop("meta")))
    bank = EmbeddingBank(meta=meta, **arrays)
    n = len(bank)
    if any(len(getattr(bank, k)) != n for k in ("episode", "step", "proprio", "action")):
        raise BankError(f"{path}: arrays have inconsistent lengths")
    if expect_model_sha256 is not None and meta.get("model_sha256") != expect_model_sha256:
        raise BankError(f"{path}: made by another checkpoint (model sha256 {meta.get('model_sha256')!r})")
    return bank


def compute_embeddings(policy: torch.nn.Module, data: ReplayData, batch_size: int = 256) -> np.ndarray:
    """``(N, D)`` float32 embeddings of every frame (policy must be in eval mode)."""
    import torch

    out = np.empty((data.num_frames, policy.embed_dim), dtype=np.float32)
    with torch.no_grad():
        for lo in range(0, data.num_frames, batch_size):
            hi = min(lo + batch_size, data.num_frames)
            images = {cam: torch.from_numpy(data.images[cam][lo:hi]) for cam in policy.config.cameras}
            out[lo:hi] = policy.encode(images, torch.from_numpy(data.state[lo:hi])).cpu().numpy()
    return out


def build_bank(
    ckpt_dir: str | Path,
    data_dir: str | Path,
    task: str | None = None,
    batch_size: int = 256,
    out_path: str | Path | None = None,
) -> Path:
    """Embed ``<data_dir>/<task>.zarr`` with the checkpoint; returns the written ``.npz`` path.

    ``task`` defaults to the checkpoint's and must match it (``CheckpointError`` otherwise).
    """
    import torch

    from .checkpoint import load_policy
    from .dataset import dataset_path, load_replay
    from .train import cpu_count

    torch.set_num_threads(cpu_count())
    policy, info = load_policy(ckpt_dir, task=task)
    data = load_replay(dataset_path(data_dir, info.task), cameras=info.config.cameras)
    fingerprint = data.fingerprint()
    if fingerprint != info.dataset_fingerprint:
        log.warning(
            "%s differs from the training data of %s (fingerprint %s != %s)",
            data.path, info.path, fingerprint, info.dataset_fingerprint,
        )  # fmt: skip
    z = compute_embeddings(policy, data, batch_size)
    episode, step = data.episode_index()
    bank = EmbeddingBank(
        z=z,
        episode=episode.astype(np.int32),
        step=step.astype(np.int32),
        proprio=data.state.astype(np.float32),
        action=data.action.astype(np.float32),
        meta={
            "task": info.task,
            "dataset_fingerprint": fingerprint,
            "dataset_path": str(data.path),
            "model_sha256": info.model_sha256,
            "checkpoint_step": info.step,
            "obs_horizon": info.config.obs_horizon,
            "embed_dim": info.config.embed_dim,
        },
    )
    path = bank.save(Path(out_path) if out_path else Path(ckpt_dir) / BANK_FILE)
    log.info("wrote %s: %d embeddings of dim %d", path, len(bank), bank.embed_dim)
    return path
