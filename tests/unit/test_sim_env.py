"""AbaSimEnv: observation layout, action validation, contact grasping, determinism."""

from __future__ import annotations

import logging
import os

import numpy as np
import pytest

from aba_proto import spaces
from services.sim.core import WORKSPACE_HI, WORKSPACE_LO, make_action
from services.sim.env import AbaSimEnv
from services.sim.tasks import ROT_CUP


@pytest.fixture(scope="module")
def cup_env() -> AbaSimEnv:
    env = AbaSimEnv("object-in-cup", "pen", image_size=48)
    yield env
    env.close()


def test_observation_layout(cup_env: AbaSimEnv) -> None:
    obs, info = cup_env.reset(seed=1)
    assert set(obs) == {"images", "segmentation", "proprio", "sim_time", "step"}
    for cam in ("front", "wrist"):
        assert obs["images"][cam].shape == (48, 48, 3) and obs["images"][cam].dtype == np.uint8
        assert obs["segmentation"][cam].shape == (48, 48) and obs["segmentation"][cam].dtype == np.uint8
    assert obs["proprio"].shape == (spaces.PROPRIO_DIM,) and obs["proprio"].dtype == np.float32
    assert obs["step"] == 0 and obs["sim_time"] > 0.0
    space = cup_env.observation_space
    assert space["images"].contains(obs["images"]) and space["segmentation"].contains(obs["segmentation"])
    assert space["proprio"].contains(obs["proprio"])
    labels = cup_env.labels
    assert labels[0] == "background" and {"table", "robot", "mug", "pen"} <= set(labels.values())
    front = {labels[i] for i in np.unique(obs["segmentation"]["front"])}
    wrist = {labels[i] for i in np.unique(obs["segmentation"]["wrist"])}
    assert {"table", "robot", "mug"} <= front and {"table", "robot", "pen"} <= wrist  # a 9 mm pen: ~1 px in front
    assert info["subgoals"] == {"grasped": False, "mode": False, "in_mug": False}
    # proprio: TCP pose and gripper width as aba_proto.spaces defines them
    pos, rot = cup_env.sim.tcp_pose()
    np.testing.assert_allclose(obs["proprio"][:3], pos, atol=1e-6)
    np.testing.assert_allclose(spaces.rot6d_to_matrix(obs["proprio"][3:9]), rot, atol=1e-5)
    assert 0.07 < obs["proprio"][9] <= 0.081  # open gripper


def test_no_welds_and_grasp_through_contact(cup_env: AbaSimEnv) -> None:
    """The pen is lifted by finger contact alone: no equality constraints exist."""
    assert cup_env.sim.model.neq == 0
    cup_env.reset(seed=2)
    demo = cup_env.demonstrator()
    lifted = False
    for _ in range(45):
        _, _, _, _, info = cup_env.step(demo.act())
        lifted |= info["subgoals"]["grasped"]
    assert lifted
    z = cup_env.sim.data.xpos[cup_env.scene.piece_bodies[0]][2]
    assert z > 0.10 and cup_env.task.held()
    assert 0.006 < cup_env.sim.gripper_width() < 0.0095  # squeezing a 9 mm pen


def test_nan_action_is_rejected(cup_env: AbaSimEnv, caplog: pytest.LogCaptureFixture) -> None:
    cup_env.reset(seed=3)
    before = cup_env.sim.proprio()
    bad = np.full(spaces.ACTION_DIM, np.nan, dtype=np.float32)
    with caplog.at_level(logging.WARNING, logger="services.sim.core"):
        obs, _, _, _, info = cup_env.step(bad)
    assert "non-finite" in info["action_rejected"]
    assert any("rejected" in r.message for r in caplog.records)
    assert np.all(np.isfinite(obs["proprio"]))
    np.testing.assert_allclose(obs["proprio"][:3], before[:3], atol=5e-3)  # held the previous target
    for bad_action in (np.ones(3), np.r_[0.5, 0, 0.2, np.zeros(6), 0.0], np.r_[0.5, 0, 0.2, np.inf, np.zeros(5), 0]):
        _, _, _, _, info = cup_env.step(bad_action)
        assert info["action_rejected"]
    assert cup_env.episode_summary()["actions_rejected"] == 4


def test_out_of_range_action_is_clipped(cup_env: AbaSimEnv) -> None:
    cup_env.reset(seed=4)
    wild = make_action(np.array([5.0, -7.0, 9.0]), ROT_CUP, 3.0)
    for _ in range(25):
        obs, _, _, _, info = cup_env.step(wild)
        assert info["action_clipped"] and info["action_rejected"] is None
    p = obs["proprio"]
    assert np.all(np.isfinite(p)) and np.all(np.isfinite(cup_env.sim.data.qvel))
    assert np.all(p[:3] > WORKSPACE_LO - 0.05) and np.all(p[:3] < WORKSPACE_HI + 0.05)
    assert p[9] < 0.002  # gripper command clipped to 1 = closed
    # an unnormalised rot6d is orthonormalised, not rejected
    raw = make_action(np.array([0.5, 0.0, 0.3]), ROT_CUP, 0.0) * np.r_[np.ones(3), 3.0 * np.ones(6), 1.0]
    _, _, _, _, info = cup_env.step(raw.astype(np.float32))
    assert info["action_rejected"] is None


def _episode(env: AbaSimEnv, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    obs, _ = env.reset(seed=seed)
    demo = env.demonstrator()
    imgs, props, acts = [obs["images"]["wrist"]], [obs["proprio"]], []
    while not demo.finished:
        a = demo.act()
        obs, *_ = env.step(a)
        acts.append(a)
        imgs.append(obs["images"]["wrist"])
        props.append(obs["proprio"])
    return np.array(imgs), np.array(props), np.array(acts), env.episode_summary()


def test_same_seed_same_episode() -> None:
    env = AbaSimEnv("sweep-trash", "mms", image_size=32)
    a = _episode(env, 11)
    b = _episode(env, 11)
    c = _episode(env, 12)
    env.close()
    for x, y in zip(a[:3], b[:3], strict=True):
        assert np.array_equal(x, y)
    assert a[3] == b[3]
    assert not np.array_equal(a[1], c[1])


def test_rendering_then_building_the_policy_stack_in_one_process_does_not_crash() -> None:
    """Mesa's llvmpipe (headless EGL) and triton's LLVM crash a process that loads triton after
    the first render (diffusers imports it); ``CameraRig`` loads triton first. In a fresh process,
    because this one may have loaded both already."""
    import subprocess
    import sys

    pytest.importorskip("triton")
    code = ("from services.sim.env import AbaSimEnv\n"
            "env = AbaSimEnv('object-in-cup', 'pen', image_size=48); env.reset(seed=0); env.close()\n"
            "import triton._C.libtriton\n"
            "from diffusers import DDIMScheduler\n"
            "print('ok')\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stdout.strip().endswith("ok"), (r.returncode, r.stderr[-2000:])


def test_render_threads_set_the_software_renderers_threads_and_refuse_nonsense(monkeypatch: pytest.MonkeyPatch) -> None:
    """The flag reaches ``LP_NUM_THREADS`` (an exported value is kept when the flag is not given); a
    negative count is a clear error. That Mesa reads it at the first context is Mesa's."""
    import argparse

    from aba_runtime.transport import TransportConfig
    from services.sim.sensors import set_render_threads
    from services.sim.service import add_args, build

    monkeypatch.setenv("LP_NUM_THREADS", "7")  # recorded: restored after the test
    set_render_threads(None)
    assert os.environ["LP_NUM_THREADS"] == "7"  # the user's own setting stays
    monkeypatch.delenv("LP_NUM_THREADS")
    set_render_threads(None)
    assert os.environ["LP_NUM_THREADS"] == "1"  # the default
    set_render_threads(0)
    assert os.environ["LP_NUM_THREADS"] == "0"
    parser = argparse.ArgumentParser()
    parser.add_argument("--namespace", default="t")
    parser.add_argument("--instance-id", default=None)
    add_args(parser)
    with pytest.raises(ValueError, match="render threads must be >= 0, got -1"):
        build(parser.parse_args(["--render-threads", "-1"]), TransportConfig())
