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


def test_putting_the_object_down_is_not_a_mode() -> None:
    """(B) judges drops: a marker lifted, put back on the table flat and released is no 'flat' drop."""
    from services.sim.core import make_action
    from services.sim.scripted import episode_rngs, make_demonstrator

    task = _task("marker")
    layout_rng, demo_rng = episode_rngs(0)
    task.reset(layout_rng)
    demo = make_demonstrator(task, demo_rng)
    while not task.subgoals["grasped"]:
        task.sim.step(demo.act())
        task.update()
    pos, rot = task.sim.tcp_pose()
    down = np.array([pos[0], pos[1], task.sim.scene.obj.parts[1].size[0] + 0.001])
    for grip, steps in ((1.0, 12), (0.0, 8)):
        for _ in range(steps):
            task.sim.step(make_action(down, rot, grip))
            task.update()
    assert task.release is not None and task.release["mode"] == "flat" and not task.release["in_air"]
    assert not task.subgoals["mode"] and not task.subgoals["in_mug"]
