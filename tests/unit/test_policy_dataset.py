"""Replay-buffer loading and the padded sequence sampler."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from aba_domain.replay_buffer import DatasetError, ReplayBuffer
from services.policy.dataset import SequenceDataset
from services.policy.synthetic import tiny_config, write_synthetic_dataset


@pytest.fixture(scope="module")
def zarr_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_synthetic_dataset(tmp_path_factory.mktemp("data"), num_episodes=3, episode_length=(20, 24))


def test_load(zarr_path: Path) -> None:
    d = ReplayBuffer.open(zarr_path).load()
    assert d.task == "toy" and d.cameras == ("front", "wrist")
    assert d.images["front"].shape == (d.n_steps, 32, 32, 3)
    assert d.state.shape == d.action.shape == (d.n_steps, 10)
    ep, step = d.episode_index()
    assert ep[0] == 0 and ep[-1] == d.n_episodes - 1 and step[0] == 0
    assert step[d.episode_ends[0]] == 0 and step[d.episode_ends[0] - 1] == d.episode_ends[0] - 1
    assert d.fingerprint() == ReplayBuffer.open(zarr_path).load().fingerprint()


def test_padding_convention(zarr_path: Path) -> None:
    d = ReplayBuffer.open(zarr_path).load()
    cfg = tiny_config()
    ds = SequenceDataset(d, cfg)
    lengths = np.diff(np.concatenate([[0], d.episode_ends]))
    # anchors per episode: t = 0 .. L - Tp + Ta - 1 + To - 1
    expected = sum(int(L) - 16 + 8 - 1 + 2 - 1 + 1 for L in lengths)
    assert len(ds) == expected
    obs, act = ds.indices(np.array([0]))
    assert obs.tolist() == [[0, 0]]  # history padded at the start
    assert act[0, 0] == 0 and act[0, -1] == 14
    obs, act = ds.indices(np.array([len(ds) - 1]))
    last = d.n_steps - 1
    assert obs[0, -1] == last - 7
    assert (act[0, 8:] == last).all() and act[0, 8 - 1] == last - 1  # actions padded at the end
    # executable rows [To-1, To-1+Ta) are all real actions
    assert len(set(act[0, cfg.action_slice].tolist())) == cfg.action_horizon


def test_batch_tensors(zarr_path: Path) -> None:
    ds = SequenceDataset(ReplayBuffer.open(zarr_path).load(), tiny_config())
    b = ds.batch(np.array([0, 3, 5]))
    assert b["images"]["front"].shape == (3, 2, 32, 32, 3)
    assert b["proprio"].shape == (3, 2, 10) and b["action"].shape == (3, 16, 10)
    item = ds[4]
    assert item["images"]["wrist"].shape == (2, 32, 32, 3) and item["action"].shape == (16, 10)


@pytest.mark.parametrize("key", ["data/action", "data/img_wrist", "meta/episode_ends", "data/state"])
def test_missing_key_is_named(tmp_path: Path, key: str) -> None:
    path = write_synthetic_dataset(tmp_path, num_episodes=2, skip_keys=(key,))
    with pytest.raises(DatasetError) as info:
        ReplayBuffer.open(path).load()
    assert str(path) in str(info.value) and key in str(info.value)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="not found"):
        ReplayBuffer.open(tmp_path / "nope.zarr").load()


def test_image_size_mismatch(zarr_path: Path) -> None:
    with pytest.raises(DatasetError, match="config expects"):
        SequenceDataset(ReplayBuffer.open(zarr_path).load(), tiny_config(image_size=48))


def test_condition_weights_skew_the_batches(zarr_path: Path) -> None:
    d = ReplayBuffer.open(zarr_path).load()
    assert d.episode_conditions() == ["toy-a", "toy-b", "toy-a"]
    ds = SequenceDataset(d, tiny_config(), {"toy-b": 1000.0})
    ids = ds.weights.multinomial(4000, replacement=True).numpy()
    episode = np.searchsorted(d.episode_ends, ds.anchor[ids], side="right")
    assert (episode == 1).mean() > 0.98  # episode 1 is the only toy-b one
    uniform = SequenceDataset(d, tiny_config())
    assert uniform.weights is None
    batch = ds.sample(8, torch.Generator().manual_seed(0))
    assert batch["action"].shape == (8, 16, 10)


def test_condition_weights_are_checked(zarr_path: Path, tmp_path: Path) -> None:
    d = ReplayBuffer.open(zarr_path).load()
    with pytest.raises(DatasetError, match=r"no episodes of condition\(s\) \['pen'\]"):
        SequenceDataset(d, tiny_config(), {"pen": 2.0})
    with pytest.raises(ValueError, match="positive"):
        SequenceDataset(d, tiny_config(), {"toy-a": 0.0})
    bare = ReplayBuffer(d.path, d.data, d.episode_ends, {**d.attrs, "episodes": []})
    with pytest.raises(DatasetError, match="does not name a condition"):
        SequenceDataset(bare, tiny_config(), {"toy-a": 2.0})
