"""Embedding bank, CLI commands (exit code 2 on bad input) and the latency benchmark."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from aba.cli.main import app
from aba_domain.embedding_bank import BANK_FILE, BankError, load_bank
from aba_lab.bench.policy import run_benchmark
from services.policy.bank_builder import build_bank
from services.policy.checkpoint import CheckpointError, load_policy
from services.policy.synthetic import tiny_config, write_synthetic_dataset
from services.policy.train import train


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("cli")
    data = root / "data"
    write_synthetic_dataset(data, num_episodes=3, episode_length=(18, 22))
    ckpt = train("toy", data, root / "ckpt", steps=3, config=tiny_config(), progress=False)
    return data, ckpt


def test_bank_rows_and_histories(trained: tuple[Path, Path]) -> None:
    data, ckpt = trained
    path = build_bank(ckpt, data)
    assert path == ckpt / BANK_FILE
    policy, info = load_policy(ckpt)
    bank = load_bank(path, expect_model_sha256=info.model_sha256)
    n = len(bank)
    assert bank.z.shape == (n, policy.embed_dim) and bank.z.dtype == np.float32
    assert bank.episode.shape == bank.step.shape == (n,) and bank.proprio.shape == (n, 10)
    assert bank.num_episodes == 3 and bank.step[0] == 0
    # rows are E(o) of single observations in eval mode
    from aba_domain.replay_buffer import ReplayBuffer

    d = ReplayBuffer.open(data / "toy.zarr").load()
    z5 = policy.encode({c: torch.from_numpy(d.images[c][5:6]) for c in policy.config.cameras}, d.state[5:6])
    np.testing.assert_allclose(bank.z[5], z5[0].numpy(), rtol=1e-4, atol=1e-5)
    hist = bank.history([0, 5])
    assert hist.shape == (2, 2, policy.embed_dim)
    np.testing.assert_array_equal(hist[0, 0], bank.z[0])  # padded at the episode start
    np.testing.assert_array_equal(hist[1], bank.z[[4, 5]])
    a = policy.act_from_embeddings(torch.from_numpy(hist), generator=torch.Generator().manual_seed(0))
    assert a.shape == (2, 16, 10)
    with pytest.raises(BankError, match="another checkpoint"):
        load_bank(path, expect_model_sha256="0" * 64)


def test_bank_task_mismatch(trained: tuple[Path, Path]) -> None:
    data, ckpt = trained
    with pytest.raises(CheckpointError, match="expected 'sweep-trash'"):
        build_bank(ckpt, data, task="sweep-trash")


def test_cli_bad_inputs_exit_2(trained: tuple[Path, Path], tmp_path: Path) -> None:
    data, ckpt = trained
    runner = CliRunner()
    r = runner.invoke(app, ["train", "--task", "nope", "--data", str(data), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "not found" in r.output
    r = runner.invoke(app, ["train", "--task", "toy", "--data", str(data), "--steps", "0"])
    assert r.exit_code == 2
    r = runner.invoke(app, ["train", "--task", "toy", "--data", str(data), "--ckpt-every", "300", "--keep-every", "500"])
    assert r.exit_code == 2 and "multiple" in r.output
    for bad in ("pen", "pen=0", "pen=x", "=2"):
        r = runner.invoke(app, ["train", "--task", "toy", "--data", str(data), "--weight", bad])
        assert r.exit_code == 2 and "CONDITION=W" in " ".join(r.output.replace("│", " ").split()), bad
    r = runner.invoke(app, ["train", "--task", "toy", "--data", str(data), "--out", str(tmp_path / "w"),
                            "--weight", "pen=2"])
    assert r.exit_code == 2 and "no episodes of condition" in " ".join(r.output.replace("│", " ").split())
    r = runner.invoke(app, ["train", "--task", "toy", "--data", str(data), "--crop", "8"])
    assert r.exit_code == 2
    r = runner.invoke(app, ["lab", "select", "--task", "object-in-cup", "--run", str(tmp_path), "--val-seed", "10000"])
    assert r.exit_code == 2 and "validation" in r.output
    r = runner.invoke(app, ["bank", "--task", "sweep-trash", "--ckpt", str(ckpt), "--data", str(data)])
    assert r.exit_code == 2 and "toy" in r.output
    r = runner.invoke(
        app, ["bank", "--task", "toy", "--ckpt", str(tmp_path / "missing"), "--data", str(data)]
    )
    assert r.exit_code == 2


def test_cli_bank_ok(trained: tuple[Path, Path]) -> None:
    data, ckpt = trained
    r = CliRunner().invoke(app, ["bank", "--task", "toy", "--ckpt", str(ckpt), "--data", str(data), "--skip", "indexes", "--skip", "profile", "--skip", "frames"])
    assert r.exit_code == 0, r.output
    assert "embedding_bank.npz" in r.output


def test_benchmark_reports_latency(trained: tuple[Path, Path]) -> None:
    _, ckpt = trained
    res = run_benchmark(ckpt, iters=5, warmup=1)
    assert res["p50_ms"] > 0 and res["p99_ms"] >= res["p50_ms"]
    assert res["ddim_steps"] == tiny_config().num_inference_steps
    res = run_benchmark(None, iters=2, warmup=1, config=tiny_config())
    assert res["checkpoint"] is None


def test_subset_of_the_training_data(trained: tuple[Path, Path], tmp_path: Path) -> None:
    from aba.cli.data import subset_of
    from aba_domain.replay_buffer import ReplayBuffer

    data, _ = trained
    full = ReplayBuffer.open(data / "toy.zarr").load()
    keep = [2, 0]
    episodes = [full.episode(i) for i in keep]
    attrs = {**full.attrs, "episodes": [full.attrs["episodes"][i] for i in keep]}
    part = ReplayBuffer.write(tmp_path / "part" / "toy.zarr", episodes, attrs)
    assert subset_of(ReplayBuffer.open(part.path).load(), full.path)
    assert not subset_of(full, part.path)  # more episodes than the "training" data
    episodes[1]["action"] = episodes[1]["action"] + 1e-3
    changed = ReplayBuffer.write(tmp_path / "changed" / "toy.zarr", episodes, attrs)
    assert not subset_of(ReplayBuffer.open(changed.path).load(), full.path)
    assert not subset_of(full, tmp_path / "missing.zarr")
