"""Plan bank: the policy's action plan for every ID observation, for the matcher's behaviour modes.

ABA clusters the plans π(·|o) of all candidates o ∈ O_q into behaviour modes (paper Sec. 4.3). A
candidate's plan depends only on its ID observation history (and the sampling noise), not on the
OOD query, so the plans of all N bank rows are computed once, with the policy's batch API
(``act_from_embeddings`` on the bank's embedding histories) and **one shared initial noise** (seed
``noise_seed``): with the noise shared, two plans differ only because their observations differ,
which is what the modes should reflect. The matcher then looks plans up by row instead of running
a 100–200-row diffusion batch per OOD step (≈ 0.6 s on 2 CPU cores).

File ``<ckpt_dir>/plan_bank.npz``: ``plans`` (N, Tp, 10) float16 absolute actions (metres, rot6d,
gripper metres — ``aba_proto.spaces``; float16 keeps ≈ 0.5 mm at 1 m, ample for clustering) and a
JSON ``meta`` (model sha256, rows, noise seed, DDIM steps).
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .checkpoint import load_policy
from .embedding_bank import EmbeddingBank, load_bank

log = logging.getLogger(__name__)
PLAN_FILE = "plan_bank.npz"


class PlanBankError(ValueError):
    """A plan bank is missing, malformed or belongs to another checkpoint / bank."""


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


def save_plans(path: Path, plans: np.ndarray, meta: dict[str, Any]) -> Path:
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, plans=plans, meta=np.array(json.dumps(meta)))
    os.replace(tmp, path)
    return path


def build_plan_bank(ckpt_dir: str | Path, noise_seed: int = 0, batch_size: int = 256, progress: bool = True) -> Path:
    """Plans for ``<ckpt_dir>/embedding_bank.npz``, written to ``<ckpt_dir>/plan_bank.npz``."""
    from .train import cpu_count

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


def load_plans(path: str | Path, expect_rows: int | None = None, expect_model_sha256: str | None = None) -> np.ndarray:
    """(N, Tp, 10) float16 plans; checks the row count and checkpoint when given."""
    path = Path(path)
    if path.is_dir():
        path = path / PLAN_FILE
    if not path.is_file():
        raise PlanBankError(f"{path}: plan bank not found (build it with `aba bank`)")
    try:
        with np.load(path, allow_pickle=False) as f:
            plans, meta = f["plans"], json.loads(str(f["meta"]))
    except Exception as exc:  # zipfile / KeyError / ValueError on a damaged file
        raise PlanBankError(f"{path}: unreadable ({exc})") from exc
    if plans.ndim != 3:
        raise PlanBankError(f"{path}: plans must be (N, Tp, A), got {plans.shape}")
    if expect_rows is not None and len(plans) != expect_rows:
        raise PlanBankError(f"{path}: {len(plans)} plans for a bank of {expect_rows} rows (rebuild with `aba bank`)")
    if expect_model_sha256 is not None and meta.get("model_sha256") != expect_model_sha256:
        raise PlanBankError(f"{path}: made by another checkpoint (rebuild with `aba bank`)")
    return plans
