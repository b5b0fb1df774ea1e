"""Scripted demonstrators: success on the ID conditions, and modes that are physical."""

from __future__ import annotations

import numpy as np
import pytest

from aba_domain.catalog import default_catalog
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


LOW_GRASP_Z = 0.0015 + 0.004  # m: pad tips 1.5 mm above the table, the pads 4 mm below the TCP


def _closing_height(actions: np.ndarray) -> float:
    """The commanded TCP height (m) when the gripper command first closes."""
    from aba_proto.spaces import ACTION_FIELDS

    shut = np.nonzero(actions[:, ACTION_FIELDS["gripper"]][:, 0] > 0.5)[0][0]
    return float(actions[shut, ACTION_FIELDS["pos"]][2])


@pytest.mark.parametrize("condition", ["pen", "marker"])
def test_a_low_grasp_closes_every_object_at_one_height_and_succeeds(condition: str) -> None:
    """``grasp="low"``: the pads close as low as the table allows, the marker's 6 mm lower than its
    centre grasp and at the pen's height, and both still go in the mug."""
    task = _task(condition)
    low = [run_demo(task, seed, grasp="low") for seed in range(4)]
    assert all(r["success"] for r in low), [r["subgoals"] for r in low]
    heights = [_closing_height(r["actions"]) for r in low]
    centre = [_closing_height(run_demo(task, seed)["actions"]) for seed in range(4)]
    assert abs(np.mean(heights) - LOW_GRASP_Z) < 0.0015  # one height (the demonstrator's noise aside)
    if condition == "marker":
        assert np.mean(centre) - np.mean(heights) > 0.005
    else:
        assert abs(np.mean(centre) - np.mean(heights)) < 0.0015  # the pen was already grasped that low
    with pytest.raises(ValueError, match="grasp"):
        run_demo(task, 0, grasp="high")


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


def _place_in_mug(task: Task, tilt_deg: float, height: float, settle_s: float) -> None:
    """Reset, put the object's long axis ``tilt_deg`` from vertical (tip down) with its lowest point
    ``height`` m above the mug's bottom, centred over the mug; simulate ``settle_s`` seconds."""
    import mujoco

    from services.sim.scene import MUG_BOTTOM
    from services.sim.scripted import episode_rngs

    layout_rng, _ = episode_rngs(0)
    task.reset(layout_rng)
    sim = task.sim
    body = sim.scene.piece_bodies[0]
    mug = task.mug_pos()
    a = np.radians(90.0 - tilt_deg)  # body x = long axis; about y by 90° − tilt puts the tip (−x end) down
    quat = np.array([np.cos(a / 2), 0.0, np.sin(a / 2), 0.0])
    sim.set_free_body(body, np.array([mug[0], mug[1], mug[2] + 0.5]), quat)
    mujoco.mj_forward(sim.model, sim.data)
    lift = mug[2] + MUG_BOTTOM + height - task.object_lowest_z()
    sim.set_free_body(body, np.array([mug[0], mug[1], mug[2] + 0.5 + lift]), quat)
    mujoco.mj_forward(sim.model, sim.data)
    for _ in range(int(settle_s / sim.model.opt.timestep)):
        mujoco.mj_step(sim.model, sim.data)
    task.update()


def test_a_pencil_standing_in_the_mug_is_in_it() -> None:
    """(C): the pencil upright on the mug's bottom (as when the open fingers prop it) sticks out with
    its centre above the rim, and counts; left alone it leans on the wall and counts too."""
    task = _task("pencil")
    _place_in_mug(task, tilt_deg=0.0, height=0.0, settle_s=0.0)
    assert task.final is not None and task.final["centre_above_rim_m"] > 0, task.final
    assert task.subgoals["in_mug"], task.why_not("in_mug")
    _place_in_mug(task, tilt_deg=3.0, height=0.005, settle_s=2.0)
    assert task.final["tilt_deg"] > 10 and task.subgoals["in_mug"], task.final


def test_an_object_on_the_rim_is_not_in_the_mug() -> None:
    task = _task("pen")
    _place_in_mug(task, tilt_deg=90.0, height=0.09, settle_s=1.0)  # dropped flat onto the rim
    assert not task.subgoals["in_mug"] and "lowest point" in task.why_not("in_mug"), task.final
