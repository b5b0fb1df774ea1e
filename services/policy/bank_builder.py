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

from aba_domain.embedding_bank import BANK_FILE, EmbeddingBank, load_bank
from aba_domain.plan_bank import PLAN_FILE, save_plans
from aba_domain.replay_buffer import ReplayBuffer, dataset_path

from . import cpu_count
from .checkpoint_info import CheckpointError, read_checkpoint_info
from .contract import ServedPolicy

log = logging.getLogger(__name__)


def load_served(ckpt_dir: str | Path, task: str | None = None, threads: int | None = None) -> ServedPolicy:
    """The checkpoint's policy behind the contract, on torch: the project's own
    (:class:`.torch_policy.TorchPolicy`) or LeRobot's (:class:`.lerobot.policy.LeRobotPolicy`,
    which needs the LeRobot environment)."""
    info = read_checkpoint_info(ckpt_dir, task=task)
    threads = threads or cpu_count()
    if info.backend == "lerobot":
        try:
            from .lerobot.policy import LeRobotPolicy
        except ImportError as exc:
            raise CheckpointError(f"{ckpt_dir}: a LeRobot policy, and LeRobot is not installed here ({exc}); "
                                  "run this in its environment (make lerobot-env)") from None
        return LeRobotPolicy(Path(ckpt_dir), task, threads)
    from .torch_policy import TorchPolicy

    return TorchPolicy(Path(ckpt_dir), info.task, "cpu", threads)


def compute_embeddings(policy: ServedPolicy, data: ReplayBuffer, batch_size: int = 256) -> np.ndarray:
    """``(N, D)`` float32 embeddings of every frame."""
    out = np.empty((data.n_steps, policy.config.embed_dim), dtype=np.float32)
    for lo in range(0, data.n_steps, batch_size):
        hi = min(lo + batch_size, data.n_steps)
        images = {cam: np.asarray(data.images[cam][lo:hi]) for cam in policy.config.cameras}
        out[lo:hi] = policy.encode(images, np.asarray(data.state[lo:hi], np.float32))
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
    info = read_checkpoint_info(ckpt_dir, task=task)
    policy = load_served(ckpt_dir, task)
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
            "backend": info.backend,
        },
    )
    path = bank.save(Path(out_path) if out_path else Path(ckpt_dir) / BANK_FILE)
    log.info("wrote %s: %d embeddings of dim %d", path, len(bank), bank.embed_dim)
    return path


def compute_plans(policy: ServedPolicy, bank: EmbeddingBank, noise_seed: int = 0, batch_size: int = 256,
                  progress: bool = True) -> np.ndarray:
    """(N, Tp, 10) float16 plans of every bank row, all from the same initial noise (the seed's)."""
    from rich.progress import track

    c = policy.config
    n = len(bank)
    out = np.empty((n, c.pred_horizon, c.action_dim), dtype=np.float16)
    starts = range(0, n, batch_size)
    for lo in track(starts, description="plans", disable=not progress):
        hi = min(lo + batch_size, n)
        z = bank.history(np.arange(lo, hi), c.obs_horizon)
        out[lo:hi] = policy.act_from_embeddings(z, int(noise_seed), shared_noise=True)
    return out


def build_plan_bank(ckpt_dir: str | Path, noise_seed: int = 0, batch_size: int = 256, progress: bool = True) -> Path:
    """Plans for ``<ckpt_dir>/embedding_bank.npz``, written to ``<ckpt_dir>/plan_bank.npz``."""
    ckpt_dir = Path(ckpt_dir)
    info = read_checkpoint_info(ckpt_dir)
    policy = load_served(ckpt_dir)
    bank = load_bank(ckpt_dir, expect_model_sha256=info.model_sha256)
    plans = compute_plans(policy, bank, noise_seed, batch_size, progress)
    meta = {"model_sha256": info.model_sha256, "rows": len(bank), "noise_seed": int(noise_seed),
            "num_inference_steps": info.config.num_inference_steps, "task": info.task}
    path = save_plans(ckpt_dir / PLAN_FILE, plans, meta)
    log.info("wrote %s: %d plans", path, len(plans))
    return path


if __name__ == "__main__":  # the bank's policy steps in another environment: aba bank runs this there
    import argparse

    parser = argparse.ArgumentParser(prog="python -m services.policy.bank_builder")
    parser.add_argument("step", choices=("embeddings", "plans"))
    parser.add_argument("ckpt", type=Path)
    parser.add_argument("--data", type=Path, default=Path("data"))
    parser.add_argument("--task", default=None)
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    made = build_bank(args.ckpt, args.data, task=args.task) if args.step == "embeddings" else build_plan_bank(args.ckpt)
    print(made)
