"""ABA around LeRobot, through LeRobot's own code in its own environment (``make lerobot-env``):

* the demonstrations exported with LeRobot's writer load back with LeRobot's ``LeRobotDataset``
  (frames, state, actions, masks, episodes) and import back into a replay buffer;
* a LeRobot ``DiffusionPolicy`` trained by ``lerobot-train`` meets the policy contract, its
  ``act`` equal to LeRobot's own ``generate_actions``; ``aba bank`` builds its ID side;
* an ABA episode on ``pencil`` runs through the LeRobot backend (the policy service in LeRobot's
  environment) on the shipped LeRobot checkpoint.

Without LeRobot's environment these tests skip, except where ``ABA_REQUIRE_LEROBOT=1`` (``.ci/run``
builds the environment and sets it), where its absence fails them."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from aba.loop.rollout import run_episode
from aba_proto import Keys
from aba_runtime.launcher import Launcher
from aba_runtime.pool import MatcherPool
from aba_runtime.supervision import default_specs
from aba_runtime.transport import client_config, free_port, open_session
from services.policy.checkpoint_info import read_checkpoint_info
from services.policy.lerobot.environment import lerobot_python
from services.policy.synthetic import write_synthetic_dataset

from ..conftest import CKPT, CPUS, ROOT

SIDE = Path(__file__).with_name("lerobot_side.py")
LEROBOT_CKPT = CKPT / "lerobot"
#: a LeRobot diffusion policy small enough to train in seconds on the synthetic 32 px images
TINY = ["crop_shape=[28,28]", "down_dims=[16,32]", "diffusion_step_embed_dim=16", "spatial_softmax_num_keypoints=8",
        "num_inference_steps=4"]


@pytest.fixture(scope="module")
def python() -> Path:
    found = lerobot_python(required=False)
    if found is None:
        if os.environ.get("ABA_REQUIRE_LEROBOT") == "1":
            pytest.fail("ABA_REQUIRE_LEROBOT=1 and no LeRobot environment: make lerobot-env")
        pytest.skip("no LeRobot environment here (make lerobot-env)")
    return found


def _in_env(python: Path, *args: str, timeout: float = 300) -> str:
    env = dict(os.environ, HF_HUB_OFFLINE="1", WANDB_MODE="disabled", OMP_WAIT_POLICY="PASSIVE")
    proc = subprocess.run([str(python), *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


@pytest.fixture(scope="module")
def exported(python: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("lerobot")
    buffer = write_synthetic_dataset(root / "data", task="toy", num_episodes=3, episode_length=(14, 18))
    dataset = root / "toy-lerobot"
    _in_env(python, "-m", "services.policy.lerobot", "export", str(buffer), str(dataset))
    imported = root / "back" / "toy.zarr"
    _in_env(python, "-m", "services.policy.lerobot", "import", str(dataset), str(imported))
    return {"root": root, "buffer": buffer, "dataset": dataset, "imported": imported}


def test_export_loads_back_with_lerobots_own_loader(python: Path, exported: dict[str, Path]) -> None:
    doc = json.loads(_in_env(python, str(SIDE), "roundtrip", str(exported["buffer"]), str(exported["dataset"]),
                             str(exported["imported"])).strip().splitlines()[-1])
    assert (doc["episodes"], doc["frames"]) == (doc["buffer_episodes"], doc["buffer_frames"]) and doc["fps"] == 10
    assert {"observation.images.front", "observation.images.wrist", "observation.state", "action",
            "aba.seg_front", "aba.seg_wrist"} <= set(doc["features"])
    err = doc["max_abs_error"]
    assert err["state"] == 0.0 and err["action"] == 0.0 and err["seg_front"] == 0.0 and err["episode_index"] == 0
    assert min(doc["psnr_db"].values()) > 30.0, doc["psnr_db"]  # lossy AV1 video, but the same frames
    assert sorted(doc["tasks"]) == ["toy: toy-a", "toy: toy-b"]  # each episode's task text names its condition
    back = doc["imported"]
    assert back["episode_ends_equal"] and back["state_equal"] and back["action_equal"] and back["seg_equal"]
    assert back["attrs_equal"]


@pytest.fixture(scope="module")
def tiny_ckpt(python: Path, exported: dict[str, Path]) -> Path:
    ckpt = exported["root"] / "ckpt" / "toy"
    _in_env(python, "-m", "services.policy.lerobot", "train", str(exported["dataset"]), "--task", "toy",
            "--run", str(exported["root"] / "run"), "--ckpt", str(ckpt), "--steps", "2", "--batch-size", "4",
            "--save-freq", "2", *(a for p in TINY for a in ("--policy", p)), timeout=600)
    return ckpt


def test_a_lerobot_trained_policy_meets_the_contract(python: Path, exported: dict[str, Path], tiny_ckpt: Path) -> None:
    info = read_checkpoint_info(tiny_ckpt, task="toy")  # the project's reader, without LeRobot
    assert info.backend == "lerobot" and info.step == 2 and info.extra["lerobot_version"] == "0.4.4"
    assert info.dataset_fingerprint == json.loads((exported["dataset"] / "meta" / "aba.json").read_text())[
        "source_fingerprint"]
    doc = json.loads(_in_env(python, str(SIDE), "contract", str(tiny_ckpt), str(exported["buffer"])).splitlines()[-1])
    assert doc["z_shape"] == [2, 2, info.config.embed_dim] == [2, 2, 2 * 16 + 10]
    assert doc["actions_shape"] == [2, info.config.pred_horizon, 10]
    assert doc["vs_generate_actions"] < 1e-6  # the contract's act is LeRobot's own inference
    assert doc["same_seed_same_actions"] == 0.0 and doc["other_seed_differs"] > 0.0
    assert doc["shared_noise_rows_equal"] < 1e-5  # one noise draw: the same z, the same plan (batched float)
    assert doc["z_proprio_tail_in_unit_range"]  # z ends with the min–max normalised state
    assert all(doc["bad_shape_errors"].values()), doc["bad_shape_errors"]  # refused with a reason
    assert doc["execute"] == [1, 9]


def test_aba_bank_builds_the_id_side_of_a_lerobot_policy(exported: dict[str, Path], tiny_ckpt: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "aba", "bank", "--task", "toy", "--ckpt", str(tiny_ckpt),
                           "--data", str(exported["buffer"].parent), "--only", "embeddings", "--only", "plans",
                           "--only", "calibration"], capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    import numpy as np

    from aba_domain.embedding_bank import load_bank
    from aba_domain.plan_bank import load_plans

    info = read_checkpoint_info(tiny_ckpt)
    bank = load_bank(tiny_ckpt, expect_model_sha256=info.model_sha256)
    assert bank.z.shape == (len(bank), info.config.embed_dim) and bank.meta["backend"] == "lerobot"
    plans = load_plans(tiny_ckpt, expect_rows=len(bank), expect_model_sha256=info.model_sha256)
    assert plans.shape == (len(bank), info.config.pred_horizon, 10) and np.isfinite(plans.astype(np.float32)).all()
    assert (tiny_ckpt / "ood_calibration.json").is_file()


def test_an_aba_episode_on_pencil_through_the_lerobot_backend(python: Path) -> None:
    ckpt = LEROBOT_CKPT / "object-in-cup"
    assert read_checkpoint_info(ckpt).backend == "lerobot"
    args = ["--checkpoints", str(LEROBOT_CKPT)]
    extra = {"policy": args, "detector": args, "matcher": [*args, "--preload", "object-in-cup"]}
    specs = default_specs(1, extra, {"policy": str(python)})
    lines: list[str] = []
    with Launcher(namespace=f"t{uuid.uuid4().hex[:10]}", port=free_port(), specs=specs, cpus=CPUS,
                  sink=lambda name, line: lines.append(f"{name} | {line}")) as launcher:
        launcher.wait_ready(180)
        session = open_session(client_config(launcher.endpoint))
        keys = Keys(launcher.namespace)
        pool = MatcherPool(session, keys)
        try:
            pool.wait_for(1, timeout=60)
            rec = run_episode(session, keys, "object-in-cup", "pencil", 1000, "aba", pool=pool, timeout=120)
        finally:
            pool.close()
            session.close()
        argv = Path(f"/proc/{launcher.procs['policy-0'].pid}/cmdline").read_bytes().decode().split("\0")
    assert not rec.reason.startswith("error"), rec.reason
    assert rec.chunks > 0 and rec.interventions > 0 and rec.feedback_requests >= 1  # ABA steered it
    assert str(python) in argv  # the policy service ran on LeRobot's interpreter
    assert any("LeRobot policy on torch" in line for line in lines), lines[-20:]
