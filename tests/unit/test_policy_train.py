"""Training: loss goes down, artefacts are written, resume continues at the saved step."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from aba_domain.replay_buffer import DatasetError
from services.policy.checkpoint import TRAIN_STATE_FILE, CheckpointError, load_policy, load_train_state
from services.policy.synthetic import tiny_config, write_synthetic_dataset
from services.policy.train import LOSS_PLOT_FILE, lr_factor, train


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("data")
    write_synthetic_dataset(d, num_episodes=4, episode_length=(20, 24))
    return d


CFG = tiny_config(lr=2e-3, warmup_steps=5, unet_dims=(32, 64), step_embed_dim=32)


def test_tiny_training_lowers_loss(data_dir: Path, tmp_path: Path) -> None:
    out = train("toy", data_dir, tmp_path / "run", steps=100, config=CFG, ckpt_every=50, progress=False)
    state = load_train_state(out / TRAIN_STATE_FILE)
    losses = state["losses"].numpy()
    assert state["step"] == 100 and len(losses) == 100
    assert np.mean(losses[-15:]) < 0.85 * np.mean(losses[:5])
    assert (out / LOSS_PLOT_FILE).stat().st_size > 1000
    policy, info = load_policy(out, task="toy")
    assert info.step == 100 and info.extra["steps_per_s"] > 0
    # the normaliser was fitted on the data: outputs lie near the data range
    assert torch.all(policy.action_normalizer.max > policy.action_normalizer.min - 1e-6)


def test_resume_continues_at_saved_step(data_dir: Path, tmp_path: Path) -> None:
    full = train("toy", data_dir, tmp_path / "full", steps=6, config=CFG, ckpt_every=3, progress=False)
    part = tmp_path / "part"
    train("toy", data_dir, part, steps=6, config=CFG, ckpt_every=3, progress=False, stop_after=4)
    assert load_train_state(part / TRAIN_STATE_FILE)["step"] == 4
    assert load_policy(part)[1].step == 4
    train("toy", data_dir, part, steps=6, config=CFG, ckpt_every=3, progress=False)
    a, b = load_train_state(full / TRAIN_STATE_FILE), load_train_state(part / TRAIN_STATE_FILE)
    assert b["step"] == 6 and len(b["losses"]) == 6
    torch.testing.assert_close(a["losses"], b["losses"])  # the same batches and noise after resuming
    for k, v in a["ema"]["averaged"].items():
        torch.testing.assert_close(v, b["ema"]["averaged"][k])


def test_resume_rejects_other_config(data_dir: Path, tmp_path: Path) -> None:
    out = train("toy", data_dir, tmp_path / "r", steps=2, config=CFG, progress=False)
    with pytest.raises(CheckpointError, match="different PolicyConfig"):
        train("toy", data_dir, out, steps=4, config=CFG.replace(lr=5e-4), progress=False)
    # resume=False starts afresh instead
    train("toy", data_dir, out, steps=1, config=CFG.replace(lr=5e-4), progress=False, resume=False)
    assert load_train_state(out / TRAIN_STATE_FILE)["step"] == 1


def test_resume_without_config_keeps_the_runs_config(data_dir: Path, tmp_path: Path) -> None:
    out = train("toy", data_dir, tmp_path / "k", steps=2, config=CFG, progress=False)
    train("toy", data_dir, out, steps=3, progress=False)  # the default config would differ
    state = load_train_state(out / TRAIN_STATE_FILE)
    assert state["step"] == 3 and state["policy_config"] == CFG.to_dict()
    with pytest.raises(CheckpointError, match="batch size"):
        train("toy", data_dir, out, steps=4, batch_size=CFG.batch_size + 1, progress=False)


def test_bad_inputs(data_dir: Path, tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="not found"):
        train("no-such-task", data_dir, tmp_path / "x", steps=1, progress=False)
    with pytest.raises(ValueError, match="positive"):
        train("toy", data_dir, tmp_path / "x", steps=0, progress=False)


def test_lr_schedule() -> None:
    assert lr_factor(0, 100, 10) == pytest.approx(0.1)
    assert lr_factor(9, 100, 10) == pytest.approx(1.0)
    assert lr_factor(10, 100, 10) == pytest.approx(1.0)
    assert lr_factor(100, 100, 10) == pytest.approx(0.0, abs=1e-9)


def test_condition_weights_and_overrides_are_part_of_the_run(data_dir: Path, tmp_path: Path) -> None:
    out = train("toy", data_dir, tmp_path / "w", steps=2, progress=False, condition_weights={"toy-b": 2.0},
                batch_size=4, overrides={"crop_size": 30})
    state = load_train_state(out / TRAIN_STATE_FILE)
    assert state["condition_weights"] == {"toy-b": 2.0}
    assert state["policy_config"]["crop_size"] == [30, 30]
    assert load_policy(out)[1].extra["condition_weights"] == {"toy-b": 2.0}
    with pytest.raises(CheckpointError, match="condition weights"):
        train("toy", data_dir, out, steps=3, progress=False)
    with pytest.raises(CheckpointError, match="without"):
        train("toy", data_dir, out, steps=3, progress=False, condition_weights={"toy-b": 2.0},
              overrides={"crop_size": 28})
    train("toy", data_dir, out, steps=3, progress=False, condition_weights={"toy-b": 2.0},
          overrides={"crop_size": 30})
    assert load_train_state(out / TRAIN_STATE_FILE)["step"] == 3
