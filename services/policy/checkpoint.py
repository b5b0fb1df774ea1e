"""Policy checkpoints: validated, checksummed, and a separate resumable training state.

A checkpoint directory holds

* ``model.safetensors``: the policy ``state_dict`` (EMA weights, normaliser buffers included);
* ``config.json``: ``{"format_version", "task", "policy_config", "embed_dim", "step",
  "dataset_fingerprint", "model_sha256", "extra"}``;
* ``train_state.pt`` (optional): raw + EMA weights, optimizer, step, RNG state, loss history.

:func:`load_policy` checks everything (config, task, checksum, keys, shapes) before building the
model and raises :class:`CheckpointError` naming the file and the problem.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from .checkpoint_info import (
    CONFIG_FILE,
    FORMAT_VERSION,
    MODEL_FILE,
    TRAIN_STATE_FILE,
    CheckpointError,
    CheckpointInfo,
    read_checkpoint_info,
    sha256_file,
)
from .model import DiffusionPolicy

log = logging.getLogger(__name__)
__all__ = ["CONFIG_FILE", "FORMAT_VERSION", "MODEL_FILE", "TRAIN_STATE_FILE", "CheckpointError", "CheckpointInfo",
           "load_policy", "load_train_state", "read_checkpoint_info", "save_checkpoint", "save_train_state",
           "sha256_file"]

def _atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def save_checkpoint(
    policy: DiffusionPolicy,
    ckpt_dir: str | Path,
    task: str,
    step: int,
    dataset_fingerprint: str,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write ``model.safetensors`` + ``config.json`` into ``ckpt_dir`` (atomically each); returns the dir.

    ``policy`` should be the EMA (averaged) model when training with EMA.
    """
    ckpt_dir = Path(ckpt_dir)
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items()}
    model_path = ckpt_dir / MODEL_FILE
    tmp = model_path.with_name(MODEL_FILE + ".tmp")
    save_file(tensors, str(tmp), metadata={"task": task, "step": str(step), "format": "aba-diffusion-policy"})
    digest = sha256_file(tmp)
    os.replace(tmp, model_path)
    meta = {
        "format_version": FORMAT_VERSION,
        "task": task,
        "policy_config": policy.config.to_dict(),
        "embed_dim": policy.config.embed_dim,
        "step": int(step),
        "dataset_fingerprint": dataset_fingerprint,
        "model_sha256": digest,
        "extra": extra or {},
    }
    _atomic_write_bytes(ckpt_dir / CONFIG_FILE, json.dumps(meta, indent=2).encode())
    return ckpt_dir



def load_policy(
    ckpt_dir: str | Path, task: str | None = None, device: str | torch.device = "cpu"
) -> tuple[DiffusionPolicy, CheckpointInfo]:
    """Validate and load a checkpoint → ``(policy, info)``; the policy is in eval mode with
    ``requires_grad`` off (inference only: ``encode`` builds no autograd graph).

    Raises:
        CheckpointError: missing files, bad JSON/config, task mismatch, checksum mismatch
            (corrupted or truncated weights), unreadable safetensors, missing/unexpected keys,
            or shape mismatch.
    """
    info = read_checkpoint_info(ckpt_dir, task)
    model_path = info.path / MODEL_FILE
    if not model_path.is_file():
        raise CheckpointError(f"{model_path}: missing")
    digest = sha256_file(model_path)
    if digest != info.model_sha256:
        raise CheckpointError(
            f"{model_path}: sha256 {digest[:12]}… does not match config.json's {info.model_sha256[:12]}… "
            "(file corrupted or truncated)"
        )
    try:
        tensors = load_file(str(model_path))
    except Exception as exc:  # safetensors raises SafetensorError / OSError
        raise CheckpointError(f"{model_path}: unreadable safetensors ({exc})") from exc
    policy = DiffusionPolicy(info.config)
    expected = policy.state_dict()
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    if missing or unexpected:
        raise CheckpointError(f"{model_path}: missing keys {missing[:5]}, unexpected keys {unexpected[:5]}")
    bad = [k for k, v in tensors.items() if v.shape != expected[k].shape]
    if bad:
        k = bad[0]
        raise CheckpointError(
            f"{model_path}: shape mismatch for {len(bad)} key(s), e.g. {k}: "
            f"{tuple(tensors[k].shape)} vs {tuple(expected[k].shape)}"
        )
    policy.load_state_dict(tensors)
    return policy.to(device).eval().requires_grad_(False), info


# --- resumable training state -------------------------------------------------------------------
def save_train_state(path: str | Path, state: dict[str, Any]) -> None:
    """``torch.save`` to ``path`` atomically. ``state`` holds tensors, dicts, lists and numbers."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_train_state(path: str | Path) -> dict[str, Any]:
    """Inverse of :func:`save_train_state` (``weights_only`` unpickling); errors → CheckpointError."""
    path = Path(path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: missing") from None
    except Exception as exc:  # truncated zip, bad pickle, ...
        raise CheckpointError(f"{path}: unreadable training state ({exc})") from exc
    for key in ("step", "model", "ema", "optimizer", "generator", "task", "policy_config"):
        if key not in state:
            raise CheckpointError(f"{path}: training state lacks {key!r}")
    return state
