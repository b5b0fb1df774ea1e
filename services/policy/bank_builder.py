"""Builds the banks the matcher and detector read, from a trained checkpoint.

* the **embedding bank** (:mod:`aba_domain.embedding_bank`): z = E(o) of every dataset row,
  computed in eval mode (center crop) with the EMA weights, rows in the dataset's frame order;
* the **plan bank** (:mod:`aba_domain.plan_bank`): ABA clusters the plans π(·|o) of all
  candidates o ∈ O_q into behaviour modes (paper Sec. 4.3). A candidate's plan depends only on
  its ID observation history (and the sampling noise), not on the OOD query, so the plans of all N
  bank rows are computed once, with the policy's batch API (``act_from_embeddings`` on the bank's
  embedding histories) and **one shared initial noise** (seed ``noise_seed``): with the noise
  shared, two plans differ only because their observations differ, which is what the modes should
  reflect. The matcher then looks plans up by row instead of running a 100–200-row diffusion
  batch per OOD step.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch

from aba_domain.embedding_bank import BANK_FILE, EmbeddingBank, load_bank
from aba_domain.plan_bank import PLAN_FILE, save_plans
from aba_domain.replay_buffer import ReplayBuffer, dataset_path

from .checkpoint import load_policy
from .train import cpu_count

log = logging.getLogger(__name__)


def compute_embeddings(policy: torch.nn.Module, data: ReplayBuffer, batch_size: int = 256) -> np.ndarray:
    """``(N, D)`` float32 embeddings of every frame (policy must be in eval mode)."""
    out = np.empty((data.n_steps, policy.embed_dim), dtype=np.float32)
    with torch.no_grad():
        for lo in range(0, data.n_steps, batch_size):
            hi = min(lo + batch_size, data.n_steps)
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
    torch.set_num_threads(cpu_count())
    policy, info = load_policy(ckpt_dir, task=task)
    data = ReplayBuffer.open(dataset_path(data_dir, info.task)).load(info.config.cameras)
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


@torch.no_grad()
def compute_plans(policy: torch.nn.Module, bank: EmbeddingBank, noise_seed: int = 0, batch_size: int = 256,
                  progress: bool = True) -> np.ndarray:
    """(N, Tp, 10) float16 plans of every bank row, all from the same initial noise."""
    from rich.progress import track

    c = policy.config
    g = torch.Generator().manual_seed(int(noise_seed))
    noise = torch.randn((1, c.pred_horizon, c.action_dim), generator=g)
    n = len(bank)
    out = np.empty((n, c.pred_horizon, c.action_dim), dtype=np.float16)
    starts = range(0, n, batch_size)
    for lo in track(starts, description="plans", disable=not progress):
        hi = min(lo + batch_size, n)
        z = bank.history(np.arange(lo, hi), c.obs_horizon)
        out[lo:hi] = policy.act_from_embeddings(z, noise=noise.expand(hi - lo, -1, -1)).cpu().numpy()
    return out


def build_plan_bank(ckpt_dir: str | Path, noise_seed: int = 0, batch_size: int = 256, progress: bool = True) -> Path:
    """Plans for ``<ckpt_dir>/embedding_bank.npz``, written to ``<ckpt_dir>/plan_bank.npz``."""
    torch.set_num_threads(cpu_count())
    ckpt_dir = Path(ckpt_dir)
    policy, info = load_policy(ckpt_dir)
    bank = load_bank(ckpt_dir, expect_model_sha256=info.model_sha256)
    plans = compute_plans(policy, bank, noise_seed, batch_size, progress)
    meta = {"model_sha256": info.model_sha256, "rows": len(bank), "noise_seed": int(noise_seed),
            "num_inference_steps": info.config.num_inference_steps, "task": info.task}
    path = save_plans(ckpt_dir / PLAN_FILE, plans, meta)
    log.info("wrote %s: %d plans", path, len(plans))
    return path
