"""The plan bank's format: the policy's action plan for every ID observation (the embedding
bank's rows), for the matcher's behaviour modes; built by ``services.policy.bank_builder``.

File ``<ckpt_dir>/plan_bank.npz``: ``plans`` (N, Tp, 10) float16 absolute actions (metres, rot6d,
gripper metres — ``aba_proto.spaces``; float16 keeps ≈ 0.5 mm at 1 m, ample for clustering) and a
JSON ``meta`` (model sha256, rows, noise seed, DDIM steps).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from aba_domain.npz import load_npz, save_npz

PLAN_FILE = "plan_bank.npz"


class PlanBankError(ValueError):
    """A plan bank is missing, malformed or belongs to another checkpoint / bank."""


def save_plans(path: Path, plans: np.ndarray, meta: dict[str, Any]) -> Path:
    """Write ``plans`` (N, Tp, A) and ``meta`` to ``path`` atomically."""
    return save_npz(path, {"plans": plans}, meta)


def load_plans(path: str | Path, expect_rows: int | None = None, expect_model_sha256: str | None = None) -> np.ndarray:
    """(N, Tp, 10) float16 plans; checks the row count and checkpoint when given."""
    path, arrays, meta = load_npz(path, "plan bank", PlanBankError, ("plans",), default_name=PLAN_FILE,
                                  hint=" (build it with `aba bank`)")
    plans = arrays["plans"]
    if plans.ndim != 3:
        raise PlanBankError(f"{path}: plans must be (N, Tp, A), got {plans.shape}")
    if expect_rows is not None and len(plans) != expect_rows:
        raise PlanBankError(f"{path}: {len(plans)} plans for a bank of {expect_rows} rows (rebuild with `aba bank`)")
    if expect_model_sha256 is not None and meta.get("model_sha256") != expect_model_sha256:
        raise PlanBankError(f"{path}: made by another checkpoint (rebuild with `aba bank`)")
    return plans
