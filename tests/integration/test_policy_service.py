"""The policy service over real Zenoh: shapes, determinism, the intervention path, concurrency, errors."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import torch
import zenoh

from aba_runtime.clients import PolicyClient, ServiceError
from aba_runtime.transport import client_config, open_session
from services.policy.checkpoint import save_checkpoint
from services.policy.model import DiffusionPolicy
from services.policy.synthetic import tiny_config

from ..conftest import make_launcher

TASK = "sweep-trash"


@pytest.fixture(scope="module")
def policy_system(tmp_path_factory: pytest.TempPathFactory):
    root = tmp_path_factory.mktemp("ckpts")
    torch.manual_seed(0)
    policy = DiffusionPolicy(tiny_config(32)).eval()
    save_checkpoint(policy, root / TASK, task=TASK, step=0, dataset_fingerprint="synthetic")
    with make_launcher(extra={"policy": ["--checkpoints", str(root)]}) as launcher:
        launcher.wait_ready(60)
        session = open_session(client_config(launcher.endpoint))
        yield launcher, session, policy
        session.close()


def _history(policy: DiffusionPolicy, to: int = 2, seed: int = 0) -> tuple[dict[str, np.ndarray], np.ndarray]:
    rng = np.random.default_rng(seed)
    h, w = policy.config.image_size
    images = {c: rng.integers(0, 255, (to, h, w, 3), dtype=np.uint8) for c in policy.config.cameras}
    return images, rng.normal(0, 0.1, (to, 10)).astype(np.float32)


def test_encode_act_and_intervention_path(policy_system: tuple) -> None:
    _launcher, session, policy = policy_system
    client = PolicyClient(session, _launcher.keys, TASK)
    images, proprio = _history(policy)
    z = client.encode(images, proprio)
    assert z.shape == (2, policy.config.embed_dim)
    with torch.inference_mode():
        local = policy.encode(images, proprio).numpy()
    np.testing.assert_allclose(z, local, rtol=1e-5, atol=1e-5)

    plan = client.act(images, proprio, seed=5)
    cfg = policy.config
    assert plan.actions.shape == (1, cfg.pred_horizon, 10) and plan.z.shape == (1, 2, cfg.embed_dim)
    assert (plan.execute_start, plan.execute_len) == (cfg.action_slice.start, cfg.action_horizon)
    again = client.act(images, proprio, seed=5)
    np.testing.assert_array_equal(plan.actions, again.actions)  # same seed → same plan
    via_z = client.act_from_embeddings(plan.z, seed=5)
    np.testing.assert_allclose(via_z.actions, plan.actions, rtol=1e-5, atol=1e-5)  # act == act_from_embeddings(E(o))

    batch = client.act_from_embeddings(np.repeat(plan.z, 6, axis=0), seed=5, shared_noise=True)
    assert batch.actions.shape == (6, cfg.pred_horizon, 10)
    np.testing.assert_allclose(batch.actions, np.repeat(batch.actions[:1], 6, axis=0), rtol=1e-5, atol=1e-5)


def test_concurrent_requests_are_all_served(policy_system: tuple) -> None:
    launcher, session, policy = policy_system
    client = PolicyClient(session, launcher.keys, TASK)
    images, proprio = _history(policy)
    with ThreadPoolExecutor(4) as pool:
        plans = list(pool.map(lambda s: client.act(images, proprio, seed=s), range(8)))
    assert len(plans) == 8 and all(p.actions.shape[0] == 1 for p in plans)


def test_bad_requests_get_clear_errors(policy_system: tuple) -> None:
    launcher, session, policy = policy_system
    images, proprio = _history(policy)
    with pytest.raises(ServiceError, match="no checkpoint for task 'object-in-cup'") as info:
        PolicyClient(session, launcher.keys, "object-in-cup").act(images, proprio)
    assert info.value.code == "unknown-task"
    client = PolicyClient(session, launcher.keys, TASK)
    with pytest.raises(ServiceError) as info:
        client.act({c: v[:, :8, :8] for c, v in images.items()}, proprio)
    assert info.value.code == "bad-shape"
    with pytest.raises(ServiceError) as info:
        client.act_from_embeddings(np.zeros((1, 2, 7), np.float32))
    assert info.value.code == "bad-shape"
    st = {s.service: s for s in launcher.statuses()}["policy"]
    assert st.state == "ready" and sum(st.rejected.values()) >= 3


def test_missing_checkpoint_folder_is_reported_not_fatal(tmp_path: Path) -> None:
    with make_launcher(extra={"policy": ["--checkpoints", str(tmp_path / "none")]}) as launcher:
        launcher.wait_ready(60)
        session: zenoh.Session = open_session(client_config(launcher.endpoint))
        try:
            with pytest.raises(ServiceError, match="no checkpoint"):
                PolicyClient(session, launcher.keys, TASK).encode(
                    {"front": np.zeros((1, 32, 32, 3), np.uint8)}, np.zeros((1, 10), np.float32))
        finally:
            session.close()
