"""DiffusionPolicy: shapes, determinism, embedding API consistency, config validation."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from services.policy.config import PolicyConfig
from services.policy.encoder import center_crop, random_crop
from services.policy.model import DiffusionPolicy
from services.policy.normalizer import MinMaxNormalizer
from services.policy.synthetic import tiny_config

B = 3


@pytest.fixture(scope="module")
def policy() -> DiffusionPolicy:
    torch.manual_seed(0)
    return DiffusionPolicy(tiny_config()).eval()


def _obs(cfg: PolicyConfig, b: int = B, seed: int = 0) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    h, w = cfg.image_size
    images = {
        c: torch.randint(0, 256, (b, cfg.obs_horizon, h, w, 3), generator=g, dtype=torch.uint8)
        for c in cfg.cameras
    }
    return images, torch.randn(b, cfg.obs_horizon, cfg.proprio_dim, generator=g)


def test_shapes(policy: DiffusionPolicy) -> None:
    cfg = policy.config
    images, proprio = _obs(cfg)
    z = policy.encode({c: v[:, -1] for c, v in images.items()}, proprio[:, -1])
    assert z.shape == (B, cfg.embed_dim) == (B, 2 * cfg.camera_feature_dim + 10)
    zh = policy.encode_history(images, proprio)
    assert zh.shape == (B, cfg.obs_horizon, cfg.embed_dim)
    actions = policy.act(images, proprio, generator=torch.Generator().manual_seed(0))
    assert actions.shape == (B, cfg.pred_horizon, 10) and actions.dtype == torch.float32
    assert actions[:, cfg.action_slice].shape == (B, cfg.action_horizon, 10)


def test_float_and_uint8_images_agree(policy: DiffusionPolicy) -> None:
    images, proprio = _obs(policy.config)
    as_float = {c: v.float() / 255.0 for c, v in images.items()}
    z8 = policy.encode_history(images, proprio)
    zf = policy.encode_history(as_float, proprio.numpy())
    torch.testing.assert_close(z8, zf)


def test_determinism_with_generator(policy: DiffusionPolicy) -> None:
    images, proprio = _obs(policy.config)
    a1 = policy.act(images, proprio, generator=torch.Generator().manual_seed(7))
    a2 = policy.act(images, proprio, generator=torch.Generator().manual_seed(7))
    a3 = policy.act(images, proprio, generator=torch.Generator().manual_seed(8))
    assert torch.equal(a1, a2)
    assert not torch.equal(a1, a3)


def test_act_equals_act_from_embeddings_of_encode(policy: DiffusionPolicy) -> None:
    images, proprio = _obs(policy.config)
    a = policy.act(images, proprio, generator=torch.Generator().manual_seed(3))
    per_step = [policy.encode({c: v[:, k] for c, v in images.items()}, proprio[:, k]) for k in range(2)]
    z = torch.stack(per_step, dim=1)
    b = policy.act_from_embeddings(z, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(a, b)


def test_batched_act_matches_rows(policy: DiffusionPolicy) -> None:
    """act_from_embeddings on B histories in one pass = B separate calls with the same noise."""
    images, proprio = _obs(policy.config)
    z = policy.encode_history(images, proprio)
    noise = torch.randn((B, policy.config.pred_horizon, 10), generator=torch.Generator().manual_seed(1))
    full = policy.act_from_embeddings(z, noise=noise)
    for i in range(B):
        row = policy.act_from_embeddings(z[i : i + 1], noise=noise[i : i + 1])
        torch.testing.assert_close(row[0], full[i], rtol=1e-3, atol=2e-3)
    with pytest.raises(ValueError, match="noise"):
        policy.act_from_embeddings(z, noise=noise[:1])


def test_eval_encoding_is_deterministic_train_is_augmented(policy: DiffusionPolicy) -> None:
    images, proprio = _obs(policy.config)
    z1 = policy.encode_history(images, proprio)
    z2 = policy.encode_history(images, proprio)
    assert torch.equal(z1, z2)
    policy.train()
    try:
        zt = policy.encode_history(images, proprio, generator=torch.Generator().manual_seed(0))
    finally:
        policy.eval()
    assert not torch.allclose(z1, zt)


def test_bad_inputs_raise(policy: DiffusionPolicy) -> None:
    images, proprio = _obs(policy.config)
    with pytest.raises(ValueError, match="lack camera"):
        policy.encode_history({"front": images["front"]}, proprio)
    with pytest.raises(ValueError, match="z_hist"):
        policy.act_from_embeddings(torch.zeros(B, 5, policy.config.embed_dim))
    bad = {c: v[:, :, :-2] for c, v in images.items()}
    with pytest.raises(ValueError, match="must be"):
        policy.encode_history(bad, proprio)


def test_loss_is_scalar_and_differentiable(policy: DiffusionPolicy) -> None:
    cfg = policy.config
    images, proprio = _obs(cfg)
    batch = {"images": images, "proprio": proprio, "action": torch.randn(B, cfg.pred_horizon, 10)}
    policy.train()
    try:
        loss = policy.compute_loss(batch, generator=torch.Generator().manual_seed(0))
        loss.backward()
    finally:
        policy.eval()
        policy.zero_grad(set_to_none=True)
    assert loss.ndim == 0 and torch.isfinite(loss)


def test_crops() -> None:
    x = torch.arange(2 * 3 * 10 * 12, dtype=torch.float32).reshape(2, 3, 10, 12)
    c = center_crop(x, (6, 8))
    assert torch.equal(c, x[:, :, 2:8, 2:10])
    r = random_crop(x, (6, 8), torch.Generator().manual_seed(0))
    assert r.shape == (2, 3, 6, 8)
    for i in range(2):  # each crop is a contiguous window of its own image
        top = int((r[i, 0, 0, 0] - x[i, 0, 0, 0]) // 12)
        left = int((r[i, 0, 0, 0] - x[i, 0, 0, 0]) % 12)
        assert torch.equal(r[i], x[i, :, top : top + 6, left : left + 8])


def test_normalizer_round_trip() -> None:
    data = np.random.default_rng(0).normal(size=(100, 4)).astype(np.float32)
    data[:, 3] = 0.5  # constant dimension
    norm = MinMaxNormalizer(4).fit(data)
    x = torch.from_numpy(data)
    y = norm.normalize(x)
    assert y[:, :3].min() >= -1 - 1e-6 and y[:, :3].max() <= 1 + 1e-6
    torch.testing.assert_close(y[:, 3], torch.zeros(100))
    torch.testing.assert_close(norm.unnormalize(y), x)
    assert set(norm.state_dict()) == {"min", "max"}
    # a sampled value off the data of a constant dimension (an always-closed gripper) is pinned to it
    noisy = y + torch.tensor([0.0, 0.0, 0.0, 0.8])
    torch.testing.assert_close(norm.unnormalize(noisy)[:, 3], torch.full((100,), 0.5))


def test_config_validation_and_json() -> None:
    cfg = PolicyConfig()
    assert PolicyConfig.from_json(cfg.to_json()) == cfg
    assert json.loads(cfg.to_json())["num_train_timesteps"] == 100
    assert cfg.beta_schedule == "squaredcos_cap_v2" and cfg.action_slice == slice(1, 9)
    with pytest.raises(ValueError, match="action_horizon"):
        PolicyConfig(action_horizon=16)
    with pytest.raises(ValueError, match="crop_size"):
        PolicyConfig(image_size=64, crop_size=84)
    with pytest.raises(ValueError, match="beta_schedule"):
        PolicyConfig(beta_schedule="cosine")
    with pytest.raises(ValueError, match="pred_horizon"):
        PolicyConfig(pred_horizon=18)
    with pytest.raises(ValueError, match="unknown field"):
        PolicyConfig.from_dict({"nonsense": 1})
    with pytest.raises(ValueError, match="batch_size"):
        PolicyConfig(batch_size=0)


def test_other_step_count_leaves_shared_scheduler_alone(policy: DiffusionPolicy) -> None:
    images, proprio = _obs(policy.config)
    z = policy.encode_history(images, proprio)
    before = policy.inference_scheduler.timesteps.clone()
    a = policy.act_from_embeddings(z, generator=torch.Generator().manual_seed(0), num_inference_steps=2)
    assert a.shape == (B, policy.config.pred_horizon, 10)
    assert torch.equal(policy.inference_scheduler.timesteps, before)
