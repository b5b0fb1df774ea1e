"""Scripted demonstrators: success on the ID conditions, and modes that are physical."""

from __future__ import annotations

import numpy as np
import pytest

from services.sim.catalog import default_catalog
from services.sim.core import Simulation
from services.sim.scene import build_scene
from services.sim.scripted import run_demo
from services.sim.tasks import TASK_CLASSES, Task


def _task(condition: str) -> Task:
    cat = default_catalog()
    cond = cat.conditions[condition]
    scene = build_scene(cond.task, cat.objects[cond.object], cat.backgrounds[cond.background], cat)
    return TASK_CLASSES[cond.task](Simulation(scene))


@pytest.mark.slow
@pytest.mark.parametrize("condition", ["paper", "mms", "pen", "marker"])
def test_id_demonstrations_succeed(condition: str) -> None:
    task = _task(condition)
    results = [run_demo(task, seed) for seed in range(20)]
    rate = np.mean([r["success"] for r in results])
    assert rate >= 0.95, [r["subgoals"] for r in results if not r["success"]]
    steps = [r["steps"] for r in results]
    lo, hi = (65, 80) if task.name == "sweep-trash" else (85, 120)
    assert lo <= min(steps) and max(steps) <= hi


@pytest.mark.slow
@pytest.mark.parametrize("condition", ["paper-bg", "mms-bg", "doritos", "napkin", "thumb-tack",
                                       "pen-bg", "marker-bg", "pencil", "battery", "block"])
def test_correct_behaviour_works_on_ood_conditions(condition: str) -> None:
    task = _task(condition)
    rate = np.mean([run_demo(task, seed)["success"] for seed in range(5)])
    assert rate >= 0.8


def test_pen_dropped_flat_misses_the_mug() -> None:
    """Wrong mode: the 14.8 cm pen carried flat lands across the 9 cm mug's rim (C fails)."""
    task = _task("pen")
    for seed in range(3):
        r = run_demo(task, seed, behaviour="flat")
        assert r["subgoals"]["grasped"] and not r["subgoals"]["mode"] and not r["subgoals"]["in_mug"]
    r = run_demo(task, 0)  # and the right mode works on the same layout
    assert r["success"]


def test_trash_swept_the_wrong_way_fails() -> None:
    task = _task("paper")
    r = run_demo(task, 0, behaviour="organic")
    assert r["subgoals"]["aligned"] and not r["subgoals"]["swept"]
