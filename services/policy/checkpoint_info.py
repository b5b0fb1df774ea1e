"""A policy checkpoint's ``config.json``, read and validated without torch (the serving path
without torch needs it; :mod:`.checkpoint` loads the weights).

A checkpoint directory holds ``model.safetensors`` (the policy ``state_dict``) and ``config.json``:
``{"format_version", "task", "policy_config", "embed_dim", "step", "dataset_fingerprint",
"model_sha256", "extra"}``, and ``"backend"`` for a policy another library wrote: ``"lerobot"`` (a
LeRobot policy folder in ``<ckpt>/lerobot/``, whose ``model.safetensors`` ``model_sha256`` names;
its ``policy_config`` holds only the contract's fields, docs/policy-contract.md).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .config import PolicyConfig

MODEL_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
TRAIN_STATE_FILE = "train_state.pt"
FORMAT_VERSION = 1
#: the backends a checkpoint may name: the project's own diffusion policy, or LeRobot's
BACKENDS = ("aba", "lerobot")
_REQUIRED = ("format_version", "task", "policy_config", "step", "dataset_fingerprint", "model_sha256")


class CheckpointError(RuntimeError):
    """A checkpoint is missing, corrupted, truncated, incompatible or for another task."""


@dataclass(frozen=True)
class CheckpointInfo:
    """What ``config.json`` says about a checkpoint."""

    path: Path
    task: str
    config: PolicyConfig
    step: int
    dataset_fingerprint: str
    model_sha256: str
    extra: dict[str, Any] = field(default_factory=dict)
    backend: str = "aba"

    @property
    def embed_dim(self) -> int:
        return self.config.embed_dim


def sha256_file(path: Path) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def read_checkpoint_info(ckpt_dir: str | Path, task: str | None = None) -> CheckpointInfo:
    """Parse and validate ``config.json`` (and the task, when given) without touching the weights."""
    ckpt_dir = Path(ckpt_dir)
    cfg_path = ckpt_dir / CONFIG_FILE
    if not ckpt_dir.is_dir():
        raise CheckpointError(f"{ckpt_dir}: checkpoint directory not found")
    if not cfg_path.is_file():
        raise CheckpointError(f"{cfg_path}: missing (not a policy checkpoint directory?)")
    try:
        meta = json.loads(cfg_path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{cfg_path}: not valid JSON ({exc})") from exc
    if not isinstance(meta, dict):
        raise CheckpointError(f"{cfg_path}: expected a JSON object")
    missing = [k for k in _REQUIRED if k not in meta]
    if missing:
        raise CheckpointError(f"{cfg_path}: missing key(s) {missing}")
    if meta["format_version"] != FORMAT_VERSION:
        raise CheckpointError(
            f"{cfg_path}: format_version {meta['format_version']} != supported {FORMAT_VERSION}"
        )
    try:
        config = PolicyConfig.from_dict(meta["policy_config"])
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{cfg_path}: invalid policy_config: {exc}") from exc
    backend = meta.get("backend", "aba")
    if backend not in BACKENDS:
        raise CheckpointError(f"{cfg_path}: backend {backend!r} is not one of {', '.join(BACKENDS)}")
    if task is not None and meta["task"] != task:
        raise CheckpointError(f"{cfg_path}: checkpoint is for task {meta['task']!r}, expected {task!r}")
    return CheckpointInfo(
        path=ckpt_dir,
        task=str(meta["task"]),
        config=config,
        step=int(meta["step"]),
        dataset_fingerprint=str(meta["dataset_fingerprint"]),
        model_sha256=str(meta["model_sha256"]),
        extra=dict(meta.get("extra") or {}),
        backend=str(backend),
    )
