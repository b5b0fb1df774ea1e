"""Checkpoint selection by validation rollout success (``aba lab select --run OUT --val-episodes K``).

Training loss says little about closed-loop success, so a candidate is judged the way the policy
is used: ``aba train --keep-every N`` keeps every N-th step's checkpoint (and the last) in
``<out>/candidates/step-NNNNNN/<task>/`` (weights and ``config.json``), and for each candidate
not judged yet ``val_episodes`` Vanilla rollouts per ID condition run on **validation** seeds
through the real services (:func:`aba_lab.eval.protocol.run_eval`). Each candidate's line goes to
``<out>/selection.jsonl``:

    {"step": 2000, "sha256": "970fe9621790", "split": "validation", "seeds": [3000, 3019],
     "successes": {"pen": 18, "marker": 19}, "episodes": 20, "total": 37, "of": 40, ...}

and the best candidate so far (most successes over all ID conditions; a tie goes to the later
step) is copied to ``<out>/best/``, the folder to ship (then ``aba bank`` it). The rollout
records stay in ``<out>/selection/step-NNNNNN/records.jsonl``. A rerun skips the steps already
judged, so selection can follow a training run that spans several sittings. Test seeds are
refused: selection is tuning.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from aba.cli.train import CANDIDATES_DIR
from aba_domain.seeds import VALIDATION, get_split

SELECTION_FILE = "selection.jsonl"
BEST_DIR = "best"
#: first validation seed of selection rollouts; kept apart from the protocol's validation runs
#: (1000-), the tuning runs (2000-) and the confirmation of a chosen candidate (4000-)
DEFAULT_SELECTION_SEED = 3000



@dataclass(frozen=True)
class Candidate:
    """One judged checkpoint: its step, weights' hash prefix and Vanilla successes per ID condition."""

    step: int
    sha256: str
    successes: dict[str, int]
    episodes: int

    @property
    def total(self) -> int:
        return sum(self.successes.values())

    @property
    def of(self) -> int:
        return self.episodes * len(self.successes)

    def better_than(self, other: Candidate | None) -> bool:
        return other is None or (self.total, self.step) > (other.total, other.step)


def read_selection(out: Path) -> list[dict[str, Any]]:
    """The lines of ``<out>/selection.jsonl`` (a torn last line is dropped)."""
    path = Path(out) / SELECTION_FILE
    if not path.is_file():
        return []
    lines = []
    for line in path.read_text().splitlines():
        try:
            lines.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return lines


def _candidate(entry: dict[str, Any]) -> Candidate:
    return Candidate(int(entry["step"]), str(entry["sha256"]), {k: int(v) for k, v in entry["successes"].items()},
                     int(entry["episodes"]))


class Selector:
    """Judges the kept candidates of one training run, and keeps the best in ``<out>/best/``."""

    def __init__(self, task: str, out: Path, episodes: int, seed: int = DEFAULT_SELECTION_SEED, workers: int = 2,
                 conditions: Sequence[str] | None = None, catalog: Sequence[Path] = ()) -> None:
        from aba_domain.catalog import load_catalog

        if episodes <= 0:
            raise ValueError(f"episodes ({episodes}) must be positive")
        get_split(VALIDATION.name).check(seed, episodes)  # selection is tuning: validation seeds only
        cat = load_catalog(list(catalog))
        chosen = list(conditions or [c.name for c in cat.id_conditions(task)])
        unknown = [c for c in chosen if c not in {x.name for x in cat.conditions_for(task)}]
        if unknown:
            raise ValueError(f"unknown condition(s) of {task}: {', '.join(unknown)}")
        self.task, self.out, self.episodes, self.seed, self.workers = task, Path(out), episodes, seed, workers
        self.conditions, self.catalog = chosen, list(catalog)

    def candidates(self) -> list[tuple[int, Path]]:
        """(step, folder holding ``<task>/``) of every kept candidate, by step."""
        found = []
        for folder in sorted((self.out / CANDIDATES_DIR).glob("step-*")):
            if (folder / self.task / "model.safetensors").is_file() and folder.name[5:].isdigit():
                found.append((int(folder.name[5:]), folder))
        return found

    def best(self) -> Candidate | None:
        best: Candidate | None = None
        for entry in read_selection(self.out):
            c = _candidate(entry)
            if c.better_than(best):
                best = c
        return best

    def run(self, on_judged: Callable[[dict[str, Any], Candidate | None], None] | None = None) -> Candidate | None:
        """Judge every candidate not judged yet (in step order); the best so far after each."""
        judged = {int(e["step"]) for e in read_selection(self.out)}
        for step, snapshot in self.candidates():
            if step in judged:
                continue
            entry = self.judge(snapshot, step)
            with (self.out / SELECTION_FILE).open("a") as f:
                f.write(json.dumps(entry) + "\n")
            best = self.best()
            if best is not None and best.step == step:
                dest = self.out / BEST_DIR
                shutil.rmtree(dest, ignore_errors=True)
                shutil.copytree(snapshot / self.task, dest)
            if on_judged is not None:
                on_judged(entry, best)
        return self.best()

    def judge(self, checkpoints: Path, step: int) -> dict[str, Any]:
        """Vanilla rollouts of the snapshot in ``checkpoints/<task>`` → the selection line."""
        from rich.console import Console

        from aba.system import command_line
        from aba_lab.eval.protocol import EvalSettings, plan_jobs, policy_identity, run_eval

        settings = EvalSettings(episodes=self.episodes, split=VALIDATION.name, seed=self.seed, workers=self.workers)
        jobs = plan_jobs([self.task], self.conditions, ["vanilla"], self.episodes, self.seed, self.catalog)
        records = run_eval(jobs, self.out / "selection" / f"step-{step:06d}", settings, checkpoints, self.catalog,
                           console=Console(stderr=True))
        broken = [r for r in records if str(r.get("reason", "")).startswith("error")]
        if broken:  # a service failure is not the policy's: judging on it would pick by luck
            raise RuntimeError(f"{len(broken)} judging rollouts of step {step} ended on a service error, e.g. "
                               f"{broken[0]['key']}: {broken[0]['reason']} (remove {self.out / 'selection'} / "
                               f"step-{step:06d} and resume)")
        successes = {c: sum(1 for r in records if r["condition"] == c and r["success"]) for c in self.conditions}
        return {"step": step, "sha256": policy_identity(checkpoints / self.task).get("sha256", ""),
                "split": VALIDATION.name, "seeds": [self.seed, self.seed + self.episodes - 1],
                "method": "vanilla", "episodes": self.episodes, "successes": successes,
                "total": sum(successes.values()), "of": self.episodes * len(self.conditions),
                "command": command_line()}
