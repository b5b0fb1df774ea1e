"""Regression pin of the shipped checkpoints' outputs (``checkpoints/<task>/``).

For each task, ``tests/fixtures/checkpoint_outputs.npz`` stores

* ``<task>/front``, ``<task>/wrist`` (H, To, 96, 96, 3) uint8 and ``<task>/proprio`` (H, To, 10):
  H = 2 fixed observation histories rendered once from the simulator (ID condition, seed 0):
  ``start`` = ``[o0, o0]`` (the control loop repeats the first observation) and ``mid`` =
  ``[o(k-1), o(k)]`` a few steps into the scripted demonstration. The arrays themselves are
  stored, so the test needs neither MuJoCo nor a renderer;
* ``<task>/z`` (H, To, D): ``policy.encode_history`` of each history (the embedding E(o));
* ``<task>/noise`` (H, Tp, 10): ``torch.randn`` from ``torch.Generator().manual_seed(seed)``
  with ``seed = NOISE_SEED + row`` — the initial DDIM noise, as the policy service draws it;
* ``<task>/actions`` (H, Tp, 10): ``policy.act(history, generator=seeded)`` (one history per
  call, B = 1, as the service calls it); rows ``config.action_slice`` are the executed ones;
* ``<task>/model_sha256``: the sha256 of the checkpoint's ``model.safetensors`` the outputs
  came from (``CheckpointInfo.model_sha256``); ``meta``: JSON (torch version, seeds, ...).

Tolerances (CPU): ``ACTION_ATOL`` on actions (positions in metres, rot6d, gripper) and
``EMBED_ATOL`` on z, both 1e-4 (0.1 mm on positions). Measured when the artifact was made (2-core
x86 VM, torch 2.15 CPU): torch threads 1 vs 2 differ by at most 1.8e-7 on actions and 0 on z;
oneDNN (mkldnn) off vs on by 2.7e-7 / 1.8e-7; a batched call vs B = 1 by 2.7e-7 / 1.5e-7. So
1e-4 leaves ~300× room for other CPUs and kernels while staying far below any behavioural change.
Weights are pinned exactly by the sha256 check; the tolerances are for code and library changes
(model, U-Net, DDIM scheduler, normaliser, diffusers/torch). Sensitivity measured with one weight
scalar += 1e-2: z moves up to 4e-4..2e-3 for encoder weights (caught); actions 3e-4..8e-4 for the
U-Net's last layer or the first conv (caught) but only 3e-6..2e-5 for a mid-U-Net weight (a
change far below behaviour, not caught numerically). Another noise seed moves actions by 8e-3
(sweep-trash) and 0.17 (object-in-cup).

When a checkpoint is retrained and shipped, the sha256 check fails first and says so; if the
new checkpoint is intended, regenerate and commit the artifact::

    .venv/bin/python -m tests.unit.test_checkpoint_regression --regenerate

(keeps the stored input histories and recomputes the outputs; ``--rerender`` re-renders the
inputs from the simulator, which needs MuJoCo with ``MUJOCO_GL=egl``). ``--check`` prints the
max differences to the artifact for torch threads 1 and 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

# before torch: the package sets OMP_WAIT_POLICY=PASSIVE (busy-waiting OpenMP threads made this
# test 3x slower on the shared 2-core machine; see services/policy/README.md, "Threads")
import services.policy  # noqa: F401

# isort: split
import numpy as np
import pytest
import torch

from services.policy.checkpoint import MODEL_FILE, load_policy, sha256_file
from services.policy.model import DiffusionPolicy

from ..conftest import ROOT

CHECKPOINTS = ROOT / "checkpoints"
FIXTURE = ROOT / "tests" / "fixtures" / "checkpoint_outputs.npz"
TASKS = {"sweep-trash": "paper", "object-in-cup": "pen"}  # task → ID condition of the input
RENDER_SEED = 0
MID_STEP = 20  # the ``mid`` history is [o(MID_STEP - 1), o(MID_STEP)]
NOISE_SEED = 1234
ACTION_ATOL = 1e-4
EMBED_ATOL = 1e-4
REGENERATE = "python -m tests.unit.test_checkpoint_regression --regenerate"


# --- computing and storing the pinned outputs ----------------------------------------------------
def render_histories(task: str, condition: str, image_size: int, obs_horizon: int) -> dict[str, np.ndarray]:
    """Render the two fixed histories from the simulator (regeneration only: needs MuJoCo)."""
    from services.sim.env import AbaSimEnv  # sets MUJOCO_GL=egl unless set

    env = AbaSimEnv(task, condition, image_size=image_size, render_segmentation=False)
    try:
        obs, _ = env.reset(seed=RENDER_SEED)
        demo = env.demonstrator()
        seen = [obs]
        while len(seen) <= MID_STEP:
            obs, *_ = env.step(demo.act())
            seen.append(obs)
    finally:
        env.close()
    histories = [[seen[0]] * obs_horizon, seen[MID_STEP - obs_horizon + 1 : MID_STEP + 1]]
    out = {
        cam: np.stack([np.stack([o["images"][cam] for o in h]) for h in histories])
        for cam in ("front", "wrist")
    }
    out["proprio"] = np.stack([np.stack([o["proprio"] for o in h]) for h in histories]).astype(np.float32)
    return out


def compute_outputs(
    policy: DiffusionPolicy, inputs: dict[str, np.ndarray], noise_seed: int = NOISE_SEED
) -> dict[str, np.ndarray]:
    """z, initial noise and actions for each stored history (row r uses seed ``noise_seed + r``)."""
    c = policy.config
    z, noise, actions = [], [], []
    for r in range(inputs["proprio"].shape[0]):
        images = {cam: inputs[cam][r : r + 1] for cam in c.cameras}
        proprio = inputs["proprio"][r : r + 1]
        z.append(policy.encode_history(images, proprio)[0].numpy())
        g = torch.Generator().manual_seed(noise_seed + r)
        noise.append(torch.randn((1, c.pred_horizon, c.action_dim), generator=g)[0].numpy())
        g = torch.Generator().manual_seed(noise_seed + r)
        actions.append(policy.act(images, proprio, generator=g)[0].numpy())
    return {"z": np.stack(z), "noise": np.stack(noise), "actions": np.stack(actions)}


def load_fixture(path: Path = FIXTURE) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as f:
        return {k: f[k] for k in f.files}


def regenerate(path: Path = FIXTURE, rerender: bool = False) -> dict[str, Any]:
    """Recompute the artifact from ``checkpoints/<task>``; keeps the stored inputs unless
    ``rerender`` (or there are none). Returns the metadata written."""
    old = load_fixture(path) if path.exists() else {}
    arrays: dict[str, np.ndarray] = {}
    for task, condition in TASKS.items():
        policy, info = load_policy(CHECKPOINTS / task, task=task)
        c = policy.config
        keys = ("front", "wrist", "proprio")
        if not rerender and all(f"{task}/{k}" in old for k in keys):
            inputs = {k: old[f"{task}/{k}"] for k in keys}
        else:
            inputs = render_histories(task, condition, c.image_size[0], c.obs_horizon)
        for k, v in {**inputs, **compute_outputs(policy, inputs)}.items():
            arrays[f"{task}/{k}"] = v
        arrays[f"{task}/model_sha256"] = np.array(info.model_sha256)
    meta = {
        "torch": torch.__version__,
        "noise_seed": NOISE_SEED,
        "render_seed": RENDER_SEED,
        "mid_step": MID_STEP,
        "conditions": TASKS,
        "histories": ["start", "mid"],
        "threads": torch.get_num_threads(),
    }
    arrays["meta"] = np.array(json.dumps(meta))
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        np.savez_compressed(f, **arrays)
    return meta


def max_differences(
    policy: DiffusionPolicy, fixture: dict[str, np.ndarray], task: str, noise_seed: int = NOISE_SEED
) -> dict[str, float]:
    """Max abs difference of z / actions / noise between ``policy`` and the stored outputs."""
    inputs = {k: fixture[f"{task}/{k}"] for k in ("front", "wrist", "proprio")}
    got = compute_outputs(policy, inputs, noise_seed)
    return {k: float(np.abs(got[k] - fixture[f"{task}/{k}"]).max()) for k in ("z", "noise", "actions")}


# --- the tests -----------------------------------------------------------------------------------
def _changed(task: str, pinned: str, now: str) -> str:
    return (
        f"checkpoints/{task}/{MODEL_FILE} changed: sha256 {now[:12]}… but "
        f"{FIXTURE.relative_to(ROOT)} was made from {pinned[:12]}…. If the new checkpoint is "
        f"intended, regenerate the artifact with `.venv/bin/{REGENERATE}` and commit it."
    )


@pytest.fixture(scope="module")
def fixture() -> dict[str, np.ndarray]:
    assert FIXTURE.is_file(), f"{FIXTURE} missing; create it with `.venv/bin/{REGENERATE}`"
    return load_fixture()


@pytest.fixture(scope="module", params=list(TASKS))
def pinned(request: pytest.FixtureRequest, fixture: dict[str, np.ndarray]) -> tuple[str, DiffusionPolicy]:
    """(task, policy) after checking the checkpoint is the one the artifact was made from."""
    task = request.param
    if f"{task}/model_sha256" not in fixture:
        pytest.fail(f"{FIXTURE.name} has no entry for {task!r}; regenerate with `.venv/bin/{REGENERATE}`")
    expected = str(fixture[f"{task}/model_sha256"])
    now = sha256_file(CHECKPOINTS / task / MODEL_FILE)
    if now != expected:
        pytest.fail(_changed(task, expected, now))
    policy, info = load_policy(CHECKPOINTS / task, task=task)
    assert info.model_sha256 == expected, _changed(task, expected, info.model_sha256)
    return task, policy


def test_inputs_have_the_checkpoint_shapes(
    pinned: tuple[str, DiffusionPolicy], fixture: dict[str, np.ndarray]
) -> None:
    task, policy = pinned
    c = policy.config
    for cam in c.cameras:
        img = fixture[f"{task}/{cam}"]
        assert img.dtype == np.uint8 and img.shape[1:] == (c.obs_horizon, *c.image_size, 3)
    assert fixture[f"{task}/proprio"].shape[1:] == (c.obs_horizon, c.proprio_dim)
    assert fixture[f"{task}/actions"].shape[1:] == (c.pred_horizon, c.action_dim)
    assert fixture[f"{task}/z"].shape[1:] == (c.obs_horizon, c.embed_dim)


def test_noise_draw_is_pinned(pinned: tuple[str, DiffusionPolicy], fixture: dict[str, np.ndarray]) -> None:
    """torch's seeded CPU normal draw is unchanged (else an action mismatch is torch's RNG, not the model)."""
    task, policy = pinned
    c = policy.config
    for r, stored in enumerate(fixture[f"{task}/noise"]):
        g = torch.Generator().manual_seed(NOISE_SEED + r)
        drawn = torch.randn((1, c.pred_horizon, c.action_dim), generator=g)[0].numpy()
        np.testing.assert_array_equal(drawn, stored, err_msg=f"torch.randn(seed={NOISE_SEED + r}) changed")


def test_embedding_matches(pinned: tuple[str, DiffusionPolicy], fixture: dict[str, np.ndarray]) -> None:
    task, policy = pinned
    inputs = {k: fixture[f"{task}/{k}"] for k in ("front", "wrist", "proprio")}
    z = policy.encode_history(inputs, inputs["proprio"]).numpy()
    np.testing.assert_allclose(
        z,
        fixture[f"{task}/z"],
        rtol=0,
        atol=EMBED_ATOL,
        err_msg=f"{task}: E(o) differs from the pinned embedding",
    )


def test_actions_match(pinned: tuple[str, DiffusionPolicy], fixture: dict[str, np.ndarray]) -> None:
    task, policy = pinned
    got = compute_outputs(policy, {k: fixture[f"{task}/{k}"] for k in ("front", "wrist", "proprio")})
    np.testing.assert_allclose(
        got["actions"],
        fixture[f"{task}/actions"],
        rtol=0,
        atol=ACTION_ATOL,
        err_msg=f"{task}: action chunk differs from the pinned one",
    )
    sl = policy.config.action_slice
    assert np.abs(got["actions"][:, sl] - fixture[f"{task}/actions"][:, sl]).max() <= ACTION_ATOL


def test_denoiser_from_stored_embeddings_and_noise(
    pinned: tuple[str, DiffusionPolicy], fixture: dict[str, np.ndarray]
) -> None:
    """``act_from_embeddings(stored z, noise=stored noise)`` gives the stored actions (pins the
    U-Net + DDIM + normaliser independently of the encoder and of torch's RNG)."""
    task, policy = pinned
    a = policy.act_from_embeddings(
        torch.from_numpy(fixture[f"{task}/z"]), noise=torch.from_numpy(fixture[f"{task}/noise"])
    ).numpy()
    np.testing.assert_allclose(
        a,
        fixture[f"{task}/actions"],
        rtol=0,
        atol=ACTION_ATOL,
        err_msg=f"{task}: denoiser output differs from the pinned actions",
    )


# --- CLI -----------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m tests.unit.test_checkpoint_regression",
        description="Regenerate or check tests/fixtures/checkpoint_outputs.npz.",
    )
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument("--regenerate", action="store_true", help="recompute outputs from checkpoints/<task>")
    mode.add_argument("--check", action="store_true", help="print max diffs to the artifact, threads 1 and 2")
    parser.add_argument(
        "--rerender", action="store_true", help="with --regenerate: re-render the inputs (MuJoCo)"
    )
    args = parser.parse_args(argv)
    if args.regenerate:
        meta = regenerate(rerender=args.rerender)
        print(f"wrote {FIXTURE} ({FIXTURE.stat().st_size} bytes): {json.dumps(meta)}")
        return 0
    fixture = load_fixture()
    for task in TASKS:
        policy, _ = load_policy(CHECKPOINTS / task, task=task)
        for threads in (1, 2):
            torch.set_num_threads(threads)
            print(task, f"threads={threads}", max_differences(policy, fixture, task))
    return 0


if __name__ == "__main__":
    sys.exit(main())
