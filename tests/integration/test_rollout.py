"""`aba rollout`: a closed-loop episode through the real services (sim ↔ policy over Zenoh)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from services.policy.checkpoint import save_checkpoint
from services.policy.config import PolicyConfig
from services.policy.model import DiffusionPolicy

from ..conftest import ROOT


@pytest.fixture(scope="module")
def random_checkpoints(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An untrained full-size policy: the loop must run whatever the policy does."""
    root = tmp_path_factory.mktemp("ckpts")
    torch.manual_seed(0)
    save_checkpoint(DiffusionPolicy(PolicyConfig()).eval(), root / "sweep-trash", task="sweep-trash", step=0,
                    dataset_fingerprint="untrained")
    return root


def test_rollout_json_through_the_services(random_checkpoints: Path, tmp_path: Path) -> None:
    gif = tmp_path / "r.gif"
    res = subprocess.run([sys.executable, "-m", "aba", "rollout", "--task", "sweep-trash", "--condition", "paper",
                          "--episodes", "1", "--seed", "3", "--json", "--video", str(gif),
                          "--checkpoints", str(random_checkpoints)], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert res.returncode == 0, res.stderr[-2000:]
    doc = json.loads(res.stdout)  # stdout is exactly one JSON document
    (ep,) = doc["episodes"]
    assert ep["seed"] == 3 and set(ep["subgoals"]) == {"A", "B"} and ep["subgoal_names"] == {"A": "aligned", "B": "swept"}
    assert 1 <= ep["steps"] <= 80 and ep["feedback_requests"] == 0
    assert ep["success"] == all(ep["subgoals"].values())
    assert doc["summary"]["episodes"] == 1 and 0.0 <= doc["summary"]["success_rate"] <= 1.0
    assert gif.stat().st_size > 1000


@pytest.mark.parametrize("argv", [
    ["--task", "juggling", "--condition", "paper"],
    ["--task", "sweep-trash", "--condition", "pen"],
    ["--task", "sweep-trash", "--condition", "paper", "--method", "telepathy"],
    ["--task", "sweep-trash", "--condition", "paper", "--episodes", "0"],
])
def test_bad_rollout_arguments_exit_2(argv: list[str]) -> None:
    res = subprocess.run([sys.executable, "-m", "aba", "rollout", *argv], capture_output=True, text=True, timeout=60,
                         cwd=ROOT)
    assert res.returncode == 2, res.stdout + res.stderr
