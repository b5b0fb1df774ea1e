"""The plan bank (the policy's plan for every ID row, one shared noise) and the matcher worker's
ID side loaded from the shipped checkpoint."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from aba_domain.embedding_bank import load_bank
from aba_domain.plan_bank import PLAN_FILE, PlanBankError, load_plans
from services.matcher.errors import MatcherError
from services.matcher.id_side import TaskSide, bank_episode_ends
from services.policy.bank_builder import build_bank, build_plan_bank, compute_plans, load_served
from services.policy.checkpoint import load_policy
from services.policy.synthetic import tiny_config, write_synthetic_dataset
from services.policy.train import train

from ..conftest import ROOT


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("plans")
    write_synthetic_dataset(root / "data", num_episodes=3, episode_length=(18, 22))
    ckpt = train("toy", root / "data", root / "ckpt", steps=2, config=tiny_config(), progress=False)
    build_bank(ckpt, root / "data", task="toy")
    return ckpt


def test_plans_for_every_row_deterministic_and_shared_noise(ckpt: Path) -> None:
    path = build_plan_bank(ckpt, progress=False)
    bank = load_bank(ckpt)
    policy, info = load_policy(ckpt)
    plans = load_plans(path, expect_rows=len(bank), expect_model_sha256=info.model_sha256)
    assert plans.shape == (len(bank), info.config.pred_horizon, info.config.action_dim) and plans.dtype == np.float16
    again = compute_plans(load_served(ckpt), bank, progress=False, batch_size=7)  # another batching, the same plans
    np.testing.assert_allclose(again.astype(np.float32), plans.astype(np.float32), atol=2e-3)
    # every plan starts from the same noise (seed 0): one row recomputed alone matches its bank entry
    import torch

    c = info.config
    noise = torch.randn((1, c.pred_horizon, c.action_dim), generator=torch.Generator().manual_seed(0))
    r = len(bank) // 2
    alone = policy.act_from_embeddings(bank.history([r]), noise=noise).numpy()[0]
    np.testing.assert_allclose(plans[r].astype(np.float32), alone, atol=2e-3)


def test_plan_bank_errors(ckpt: Path, tmp_path: Path) -> None:
    build_plan_bank(ckpt, progress=False)
    with pytest.raises(PlanBankError, match="plans for a bank"):
        load_plans(ckpt, expect_rows=3)
    with pytest.raises(PlanBankError, match="another checkpoint"):
        load_plans(ckpt, expect_model_sha256="0" * 64)
    with pytest.raises(PlanBankError, match="not found"):
        load_plans(tmp_path)
    (tmp_path / PLAN_FILE).write_bytes(b"not a zip")
    with pytest.raises(PlanBankError, match="unreadable"):
        load_plans(tmp_path)


def test_task_side_from_the_shipped_checkpoint() -> None:
    from aba_domain.catalog import load_catalog

    side = TaskSide("sweep-trash", ROOT / "checkpoints" / "sweep-trash", ROOT / "no-data", load_catalog().labels())
    bank = side.bank
    ends = bank_episode_ends(bank)
    assert ends[-1] == len(bank) and len(ends) == bank.num_episodes
    rows = np.array([0, 5, 17, len(bank) - 1])
    np.testing.assert_allclose(side.z_hat(rows), bank.history(rows).mean(0), rtol=1e-6)
    assert side.plans_of(rows).shape == (4, 16, 10) and side.plans_of(rows).dtype == np.float32
    m = side.matcher("sim")  # from checkpoints/sweep-trash/masks-sim.npz, checked against the bank's rows
    assert len(m.index) == len(bank) and "crumpled paper" in m.id_labels
    with pytest.raises(MatcherError, match="unknown segmentation backend"):
        side.matcher("sam")
    with pytest.raises(MatcherError, match="dataset"):
        side.features()  # dino-embed needs the dataset's images
