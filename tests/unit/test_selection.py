"""Checkpoint selection by validation rollouts: the training hook's calls and the selector's
bookkeeping (which steps it judges, which it keeps, resume, the split it refuses). The rollouts
themselves are replaced here by a fixed table: they run for real in the integration tests of
``aba eval``, which ``judge`` calls."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from aba.app.selection import BEST_DIR, SELECTION_FILE, ValidationSelector, read_selection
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


class _TableSelector(ValidationSelector):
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


def test_selector_keeps_the_best_and_resumes(tmp_path: Path) -> None:
    table = {1000: {"pen": 14, "marker": 18}, 2000: {"pen": 18, "marker": 19}, 3000: {"pen": 19, "marker": 18},
             3500: {"pen": 12, "marker": 12}}
    sel = _TableSelector(table, out=tmp_path / "run", total_steps=3500, select_every=1000, episodes=20)
    ckpt = tmp_path / "run"
    for step in (500, 1000, 1500, 2000, 3000, 3500):
        sel(_checkpoint(ckpt, step), step)
    assert sel.judged == [1000, 2000, 3000, 3500]  # every 1000th and the last; 500 and 1500 skipped
    best = sel.best()
    assert best is not None and (best.step, best.total, best.of) == (3000, 37, 40)  # a tie goes to the later
    assert (tmp_path / "run" / BEST_DIR / "model.safetensors").read_text() == "weights 3000"
    assert [e["step"] for e in read_selection(tmp_path / "run")] == [1000, 2000, 3000, 3500]

    again = _TableSelector(table, out=tmp_path / "run", total_steps=3500, select_every=1000, episodes=20)
    again(_checkpoint(ckpt, 3000), 3000)  # a resumed run does not judge a step twice
    assert again.judged == []
    with (tmp_path / "run" / SELECTION_FILE).open("a") as f:
        f.write('{"step": 40')  # a torn last line is ignored
    assert again.best() == best


def test_selector_refuses_test_seeds_and_unknown_conditions(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="validation"):
        ValidationSelector("object-in-cup", tmp_path, 100, 50, 20, seed=10000)
    with pytest.raises(ValueError, match="unknown condition"):
        ValidationSelector("object-in-cup", tmp_path, 100, 50, 20, conditions=["crayon"])
    with pytest.raises(ValueError, match="positive"):
        ValidationSelector("object-in-cup", tmp_path, 100, 0, 20)
