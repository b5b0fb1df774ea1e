"""The LeRobot backend's parts that run in the project's own environment (without LeRobot):
choosing the backend, the trainer's command line, the checkpoint's ``backend``, and the refusals
where LeRobot's environment is missing. The LeRobot side itself: tests/integration/test_lerobot_backend.py."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from aba.cli.main import app
from aba.system import InputError, policy_backend
from aba_runtime.service import RequestError
from services.policy.checkpoint_info import CheckpointError, read_checkpoint_info
from services.policy.lerobot.environment import ENV_VAR, LeRobotEnvError, lerobot_python
from services.policy.lerobot.training import CPU_RECIPE, LAST, train_command
from services.policy.runtime import PolicyRuntime

from ..conftest import CKPT


def test_the_backend_picks_its_checkpoints_and_interpreter(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    assert policy_backend("aba") == (Path("checkpoints"), None)
    assert policy_backend("aba", tmp_path) == (tmp_path, None)
    with pytest.raises(InputError, match="unknown policy backend 'nope'"):
        policy_backend("nope")
    monkeypatch.setenv(ENV_VAR, str(tmp_path / "missing" / "python"))
    with pytest.raises(InputError, match="make lerobot-env"):
        policy_backend("lerobot")
    assert lerobot_python(required=False) is None
    fake = tmp_path / "python"
    fake.write_text("#!/bin/sh\n")
    fake.chmod(0o755)
    monkeypatch.setenv(ENV_VAR, str(fake))
    assert policy_backend("lerobot") == (Path("checkpoints") / "lerobot", str(fake))


def test_rollout_refuses_a_missing_lerobot_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv(ENV_VAR, str(tmp_path / "none"))
    r = CliRunner().invoke(app, ["rollout", "--task", "object-in-cup", "--condition", "pencil",
                                 "--policy-backend", "lerobot"])
    assert r.exit_code == 2 and "make lerobot-env" in r.output
    r = CliRunner().invoke(app, ["rollout", "--task", "object-in-cup", "--condition", "pencil",
                                 "--policy-backend", "lerobot", "--connect", "tcp/127.0.0.1:1"])
    assert r.exit_code == 2 and "--policy-backend" in r.output
    with pytest.raises(LeRobotEnvError, match="make lerobot-env"):
        lerobot_python()


def test_the_trainer_command_is_lerobots_own_resumed_from_its_last_checkpoint(tmp_path: Path) -> None:
    data, out = tmp_path / "ds", tmp_path / "run"
    argv = train_command(data, out, 500, 32, 250, 0, 1, {"down_dims": "[16,32]"})
    assert argv[1:3] == ["-m", "lerobot.scripts.lerobot_train"] and "--resume=true" not in argv
    assert f"--dataset.root={data}" in argv and "--policy.type=diffusion" in argv
    assert "--policy.pretrained_backbone_weights=null" in argv  # nothing downloaded
    assert "--policy.down_dims=[16,32]" in argv and f"--policy.down_dims={CPU_RECIPE['down_dims']}" not in argv
    assert "--steps=500" in argv and "--batch_size=32" in argv
    (out / LAST).mkdir(parents=True)
    (out / LAST / "train_config.json").write_text("{}")
    again = train_command(data, out, 1000, 32, 250, 0, 1)
    assert "--resume=true" in again and f"--config_path={out / LAST / 'train_config.json'}" in again
    assert not any(a.startswith("--policy.") for a in again) and "--steps=1000" in again


def _lerobot_ckpt(tmp_path: Path, backend: str = "lerobot") -> Path:
    ckpt = tmp_path / "checkpoints" / "object-in-cup"
    ckpt.mkdir(parents=True)
    meta = json.loads((CKPT / "object-in-cup" / "config.json").read_text())
    meta.update(backend=backend, policy_config={"cameras": ["front", "wrist"]})
    (ckpt / "config.json").write_text(json.dumps(meta))
    return ckpt


def test_a_checkpoint_names_its_backend(tmp_path: Path) -> None:
    assert read_checkpoint_info(CKPT / "object-in-cup").backend == "aba"
    assert read_checkpoint_info(_lerobot_ckpt(tmp_path)).backend == "lerobot"
    shutil.rmtree(tmp_path / "checkpoints")
    with pytest.raises(CheckpointError, match="backend 'tensorflow' is not one of aba, lerobot"):
        read_checkpoint_info(_lerobot_ckpt(tmp_path, "tensorflow"))


def test_the_policy_service_refuses_a_lerobot_policy_without_lerobot(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    _lerobot_ckpt(tmp_path)
    runtime = PolicyRuntime(tmp_path / "checkpoints")
    with pytest.raises(RequestError, match="LeRobot's environment") as err:
        runtime.get("object-in-cup")
    assert err.value.code == "bad-checkpoint"
