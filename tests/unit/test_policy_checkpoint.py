"""Checkpoint round trip and validation errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from services.policy.checkpoint import (
    CONFIG_FILE,
    MODEL_FILE,
    CheckpointError,
    load_policy,
    load_train_state,
    read_checkpoint_info,
    save_checkpoint,
    sha256_file,
)
from services.policy.model import DiffusionPolicy
from services.policy.synthetic import tiny_config


@pytest.fixture()
def ckpt(tmp_path: Path) -> tuple[Path, DiffusionPolicy]:
    torch.manual_seed(0)
    policy = DiffusionPolicy(tiny_config()).eval()
    policy.action_normalizer.fit(torch.rand(50, 10) * 3)  # non-trivial normaliser stats
    policy.proprio_normalizer.fit(torch.rand(50, 10))
    save_checkpoint(policy, tmp_path / "ckpt", task="toy", step=12, dataset_fingerprint="abc")
    return tmp_path / "ckpt", policy


def _obs(policy: DiffusionPolicy) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    h, w = policy.config.image_size
    imgs = {
        c: torch.randint(0, 256, (2, 2, h, w, 3), generator=g, dtype=torch.uint8)
        for c in policy.config.cameras
    }
    return imgs, torch.rand(2, 2, 10, generator=g)


def test_round_trip_identical_outputs(ckpt: tuple[Path, DiffusionPolicy]) -> None:
    path, policy = ckpt
    loaded, info = load_policy(path, task="toy")
    assert info.step == 12 and info.task == "toy" and info.dataset_fingerprint == "abc"
    assert info.config == policy.config and not loaded.training
    imgs, q = _obs(policy)
    a = policy.act(imgs, q, generator=torch.Generator().manual_seed(5))
    b = loaded.act(imgs, q, generator=torch.Generator().manual_seed(5))
    assert torch.equal(a, b)
    assert torch.equal(loaded.action_normalizer.max, policy.action_normalizer.max)
    meta = json.loads((path / CONFIG_FILE).read_text())
    assert meta["embed_dim"] == policy.config.embed_dim
    assert meta["model_sha256"] == sha256_file(path / MODEL_FILE)


def test_task_mismatch(ckpt: tuple[Path, DiffusionPolicy]) -> None:
    path, _ = ckpt
    with pytest.raises(CheckpointError, match=r"task 'toy', expected 'sweep-trash'"):
        load_policy(path, task="sweep-trash")


def test_corrupted_file(ckpt: tuple[Path, DiffusionPolicy]) -> None:
    path, _ = ckpt
    model = path / MODEL_FILE
    raw = bytearray(model.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    model.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match="corrupted or truncated") as info:
        load_policy(path)
    assert str(model) in str(info.value)


def test_truncated_file(ckpt: tuple[Path, DiffusionPolicy]) -> None:
    path, _ = ckpt
    model = path / MODEL_FILE
    model.write_bytes(model.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="corrupted or truncated"):
        load_policy(path)


def test_missing_keys(ckpt: tuple[Path, DiffusionPolicy]) -> None:
    path, _ = ckpt
    model = path / MODEL_FILE
    tensors = load_file(str(model))
    tensors.pop("action_normalizer.max")
    save_file(tensors, str(model))
    meta = json.loads((path / CONFIG_FILE).read_text())
    meta["model_sha256"] = sha256_file(model)  # a consistent file that lacks a key
    (path / CONFIG_FILE).write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match=r"missing keys \['action_normalizer.max'\]"):
        load_policy(path)


def test_missing_and_bad_config(tmp_path: Path, ckpt: tuple[Path, DiffusionPolicy]) -> None:
    with pytest.raises(CheckpointError, match="not found"):
        load_policy(tmp_path / "nowhere")
    path, _ = ckpt
    (path / CONFIG_FILE).write_text("{not json")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        read_checkpoint_info(path)
    (path / CONFIG_FILE).write_text(json.dumps({"format_version": 1}))
    with pytest.raises(CheckpointError, match="missing key"):
        read_checkpoint_info(path)


def test_missing_model_file(ckpt: tuple[Path, DiffusionPolicy]) -> None:
    path, _ = ckpt
    (path / MODEL_FILE).unlink()
    with pytest.raises(CheckpointError, match="missing"):
        load_policy(path)


def test_bad_train_state(tmp_path: Path) -> None:
    p = tmp_path / "train_state.pt"
    p.write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="unreadable"):
        load_train_state(p)
    torch.save({"step": 1}, p)
    with pytest.raises(CheckpointError, match="lacks"):
        load_train_state(p)
