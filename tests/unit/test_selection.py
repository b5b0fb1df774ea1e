"""Checkpoint selection by validation rollouts: the training hook's calls, the candidates it keeps,
and the selector's bookkeeping (which it judges, the best, a rerun after more training, the split
it refuses). The rollouts are replaced here by a fixed table: they run for real in the
integration tests of ``aba lab eval``, which ``judge`` calls."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from aba.cli.train import CandidateKeeper
from aba_lab.eval.selection import BEST_DIR, SELECTION_FILE, Selector, read_selection
from services.policy.synthetic import tiny_config, write_synthetic_dataset
from services.policy.train import train


def test_train_calls_the_hook_after_each_checkpoint(tmp_path: Path) -> None:
    data = tmp_path / "data"
    write_synthetic_dataset(data, num_episodes=2, episode_length=(18, 20))
    calls: list[tuple[Path, int]] = []

    def hook(out: Path, step: int) -> None:
        assert (out / "model.safetensors").is_file()
        assert json.loads((out / "config.json").read_text())["step"] == step  # the checkpoint of that step
        calls.append((out, step))

    out = train("toy", data, tmp_path / "ckpt", steps=5, ckpt_every=2, config=tiny_config(), progress=False,
                on_checkpoint=hook)
    assert calls == [(out, 2), (out, 4), (out, 5)]
    calls.clear()  # resumed (at its last step): the hook is offered that checkpoint again
    train("toy", data, tmp_path / "ckpt", steps=7, ckpt_every=2, config=tiny_config(), progress=False,
          on_checkpoint=hook)
    assert calls == [(out, 5), (out, 6), (out, 7)]


def test_the_keeper_copies_every_nth_step_and_the_last(tmp_path: Path) -> None:
    keep = CandidateKeeper("object-in-cup", tmp_path / "run", total_steps=3500, every=1000)
    for step in (500, 1000, 1500, 2000, 3000, 3500):
        keep(_checkpoint(tmp_path / "run", step), step)
    kept = sorted(p.name for p in (tmp_path / "run" / "candidates").iterdir())
    assert kept == ["step-001000", "step-002000", "step-003000", "step-003500"]
    weights = tmp_path / "run" / "candidates" / "step-002000" / "object-in-cup" / "model.safetensors"
    assert weights.read_text() == "weights 2000"


class _TableSelector(Selector):
    """Judges by a table step → successes instead of rollouts."""

    def __init__(self, table: dict[int, dict[str, int]], **kw: Any) -> None:
        super().__init__("object-in-cup", **kw)
        self.table, self.judged = table, []

    def judge(self, checkpoints: Path, step: int) -> dict[str, Any]:
        self.judged.append(step)
        assert (checkpoints / self.task / "model.safetensors").read_text() == f"weights {step}"
        s = self.table[step]
        return {"step": step, "sha256": f"sha{step}", "split": "validation", "episodes": self.episodes,
                "successes": s, "total": sum(s.values()), "of": self.episodes * len(s)}


def _checkpoint(folder: Path, step: int) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "model.safetensors").write_text(f"weights {step}")
    (folder / "config.json").write_text(json.dumps({"step": step}))
    return folder


def test_selector_keeps_the_best_and_judges_each_candidate_once(tmp_path: Path) -> None:
    table = {1000: {"pen": 14, "marker": 18}, 2000: {"pen": 18, "marker": 19}, 3000: {"pen": 19, "marker": 18},
             3500: {"pen": 12, "marker": 12}}
    keep = CandidateKeeper("object-in-cup", tmp_path / "run", total_steps=3500, every=1000)
    for step in (1000, 2000):
        keep(_checkpoint(tmp_path / "run", step), step)
    sel = _TableSelector(table, out=tmp_path / "run", episodes=20)
    assert sel.run() is not None and sel.judged == [1000, 2000]
    for step in (3000, 3500):  # training went on in another sitting
        keep(_checkpoint(tmp_path / "run", step), step)
    again = _TableSelector(table, out=tmp_path / "run", episodes=20)
    best = again.run()
    assert again.judged == [3000, 3500]  # the steps judged before are not judged twice
    assert best is not None and (best.step, best.total, best.of) == (3000, 37, 40)  # a tie goes to the later
    assert (tmp_path / "run" / BEST_DIR / "model.safetensors").read_text() == "weights 3000"
    assert [e["step"] for e in read_selection(tmp_path / "run")] == [1000, 2000, 3000, 3500]
    with (tmp_path / "run" / SELECTION_FILE).open("a") as f:
        f.write('{"step": 40')  # a torn last line is ignored
    assert again.best() == best


def test_selector_refuses_test_seeds_and_unknown_conditions(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="validation"):
        Selector("object-in-cup", tmp_path, 20, seed=10000)
    with pytest.raises(ValueError, match="unknown condition"):
        Selector("object-in-cup", tmp_path, 20, conditions=["crayon"])
    with pytest.raises(ValueError, match="positive"):
        Selector("object-in-cup", tmp_path, 0)
