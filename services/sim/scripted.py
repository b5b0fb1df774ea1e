"""Scripted demonstrators: privileged-state planners that act through the policy's action interface.

A demonstrator reads the simulator's state (object and mug poses) to plan, and emits one action
(10,) per control step — an absolute TCP target (``aba_proto.spaces``) — exactly what a policy
emits. Plans are sequences of segments (linear in position, slerp in rotation, a gripper
command), generated phase by phase so later phases use the state reached so far. Randomness
(per-episode offsets and speeds, per-step target noise) comes from the generator it is given.

``mode`` / ``category`` default to the object's declared behaviour; passing the other one runs
the wrong behaviour (used to show that the modes are physical).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from .core import make_action
from .robot import PAD_BELOW_TCP
from .scene import MUG_HEIGHT, TABLE_TOP_Z, WIPER_BLADE_HALF, WIPER_BLADE_Z, object_aabb
from .tasks import ObjectInCup, SweepTrash, Task, mat_to_quat, rot_z

POS_NOISE = 0.0008  # m, per-step target noise (σ)


@dataclass(frozen=True)
class Segment:
    """Move to ``pos`` (3,) / ``rot`` (3, 3) in ``steps`` control steps with gripper ``grip``."""

    pos: np.ndarray
    rot: np.ndarray
    grip: float
    steps: int


def _slerp(q0: np.ndarray, q1: np.ndarray, t: float) -> np.ndarray:
    dot = float(np.dot(q0, q1))
    if dot < 0.0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0 + t * (q1 - q0)
        return q / np.linalg.norm(q)
    th = np.arccos(dot)
    return (np.sin((1 - t) * th) * q0 + np.sin(t * th) * q1) / np.sin(th)


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def rot_local_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


class Demonstrator:
    """Base: turns a lazily generated list of segments into per-step actions."""

    def __init__(self, task: Task, rng: np.random.Generator) -> None:
        self.task = task
        self.sim = task.sim
        self.rng = rng
        pos, rot = self.sim.tcp_pose()
        self._pos, self._rot = pos, rot
        self._grip = float(self.sim.last_target[2]) if self.sim.last_target else 0.0
        self.finished = False  # True once the plan is done (it then holds the last target)
        self._actions = self._run()

    def phases(self) -> Iterator[Callable[[], list[Segment]]]:
        raise NotImplementedError

    def _run(self) -> Iterator[np.ndarray]:
        for phase in self.phases():
            for seg in phase():
                q0, q1 = mat_to_quat(self._rot), mat_to_quat(seg.rot)
                p0 = self._pos
                for k in range(seg.steps):
                    t = (k + 1) / seg.steps
                    s = 0.5 - 0.5 * np.cos(np.pi * t)  # smooth start and stop
                    pos = (1 - s) * p0 + s * seg.pos
                    rot = _quat_to_mat(_slerp(q0, q1, s))
                    noisy = pos + self.rng.normal(0.0, POS_NOISE, 3)
                    yield make_action(noisy, rot, seg.grip)
                self._pos, self._rot, self._grip = seg.pos, seg.rot, seg.grip
        self.finished = True
        while True:  # hold the last target
            yield make_action(self._pos, self._rot, self._grip)

    def act(self) -> np.ndarray:
        """The next action (10,) float32."""
        return next(self._actions)

    def hold(self, steps: int) -> Segment:
        return Segment(self._pos, self._rot, self._grip, steps)


class SweepDemonstrator(Demonstrator):
    """Hover beside the trash, lower the blade, push it across the goal line, lift."""

    def __init__(self, task: SweepTrash, rng: np.random.Generator, category: str | None = None) -> None:
        self.category = category or task.obj.category
        super().__init__(task, rng)

    def phases(self) -> Iterator[Callable[[], list[Segment]]]:
        task: SweepTrash = self.task  # type: ignore[assignment]
        rng = self.rng
        direction = 1.0 if self.category == "recycling" else -1.0
        rot = task.start_rot
        blade_below_tcp = -(WIPER_BLADE_Z - WIPER_BLADE_HALF[2])
        z_low = TABLE_TOP_Z + 0.0008 + blade_below_tcp  # blade skims the table
        z_high = z_low + 0.08 + rng.uniform(-0.01, 0.01)
        speed = rng.uniform(0.9, 1.1)

        def approach() -> list[Segment]:
            look = self.hold(3)
            centre = task.piece_positions()[:, :2].mean(axis=0)
            # The blade's offset from the TCP (the wiper may have settled slightly off-centre).
            offset = task.blade_bottom()[:2] - self.sim.tcp_pose()[0][:2]
            x = centre[0] - offset[0] + rng.uniform(-0.004, 0.004)
            y = centre[1] - offset[1] - direction * (0.072 + rng.uniform(-0.008, 0.008))
            self._target_x, self._offset = x, offset
            return [look, Segment(np.array([x, y, z_high]), rot, 1.0, int(13 * speed)),
                    Segment(np.array([x, y, z_low]), rot, 1.0, int(9 * speed)),
                    Segment(np.array([x, y, z_low]), rot, 1.0, 2)]

        def push() -> list[Segment]:
            y_end = direction * (0.25 + rng.uniform(-0.01, 0.01)) - self._offset[1]
            n = int(30 * speed)
            end = np.array([self._target_x, y_end, z_high])
            return [Segment(np.array([self._target_x, y_end, z_low]), rot, 1.0, n),
                    Segment(end, rot, 1.0, 8), Segment(end, rot, 1.0, 6)]

        yield approach
        yield push


#: where the cup demonstrator closes the pads on an object: ``centre`` on its axis as far as the
#: table allows (each object at its own height), ``low`` as low as the table allows (one TCP height
#: for every object, so that a policy need not tell objects apart by a height its cameras miss)
GRASPS = ("centre", "low")


def check_grasp(task: str, grasp: str) -> str:
    """``grasp`` when ``task``'s demonstrator has it (sweep-trash: ``centre`` only), else ValueError."""
    have = GRASPS if task == "object-in-cup" else GRASPS[:1]
    if grasp not in have:
        raise ValueError(f"grasp {grasp!r}: {task} demonstrations have {', '.join(have)}")
    return grasp


class CupDemonstrator(Demonstrator):
    """Grasp, carry and release the object in its mode (``upright`` or ``flat``), closing the
    pads at ``grasp`` height (:data:`GRASPS`)."""

    def __init__(self, task: ObjectInCup, rng: np.random.Generator, mode: str | None = None,
                 grasp: str = "centre") -> None:
        self.mode = mode or task.obj.mode
        self.grasp = check_grasp(task.name, grasp)
        super().__init__(task, rng)

    def phases(self) -> Iterator[Callable[[], list[Segment]]]:
        task: ObjectInCup = self.task  # type: ignore[assignment]
        sim, rng = self.sim, self.rng
        lo, hi = object_aabb(task.obj)
        body = sim.scene.piece_bodies[0]
        speed = rng.uniform(0.9, 1.1)
        rim = TABLE_TOP_Z + MUG_HEIGHT
        upright = self.mode == "upright"

        def grasp() -> list[Segment]:
            pos, rot_obj = sim.body_pose(body)
            axis = rot_obj[:, 0]
            yaw = np.arctan2(axis[1], axis[0])
            # upright: near the +x end (the rest hangs below once turned); flat: at the middle
            along = hi[0] - min(0.03, 0.25 * (hi[0] - lo[0])) if upright else 0.5 * (hi[0] + lo[0])
            along += rng.uniform(-0.004, 0.004)
            g = pos + axis * along
            self._rot_grasp = rot_z(yaw - np.pi / 2) @ task.start_rot
            self._below = along - lo[0]  # length hanging below the grasp point once upright
            # Pads centred on the object's axis as far as the table allows (pad tips 1.5 mm above it),
            # or (low) always that low.
            z_low = TABLE_TOP_Z + 0.0015 + PAD_BELOW_TCP
            z = z_low if self.grasp == "low" else max(pos[2] + 0.001, z_low)
            above = np.array([g[0], g[1], z + 0.09])
            return [self.hold(3), Segment(above, self._rot_grasp, 0.0, int(12 * speed)),
                    Segment(np.array([g[0], g[1], z]), self._rot_grasp, 0.0, int(9 * speed)),
                    Segment(np.array([g[0], g[1], z]), self._rot_grasp, 1.0, 5)]

        def carry() -> list[Segment]:
            mug = task.mug_pos()
            pos, _ = sim.tcp_pose()
            if upright:
                z_carry = rim + self._below + 0.05
                rot_final = self._rot_grasp @ rot_local_y(np.pi / 2)
                lift = np.array([pos[0], pos[1], z_carry])
                return [Segment(lift, self._rot_grasp, 1.0, int(12 * speed)),
                        Segment(np.array([mug[0], mug[1] - 0.02, z_carry]), rot_final, 1.0, int(18 * speed)),
                        Segment(np.array([mug[0], mug[1], z_carry]), rot_final, 1.0, 4)]
            z_carry = rim + 0.09
            return [Segment(np.array([pos[0], pos[1], z_carry]), self._rot_grasp, 1.0, int(10 * speed)),
                    Segment(np.array([mug[0], mug[1], z_carry]), self._rot_grasp, 1.0, int(16 * speed))]

        def place() -> list[Segment]:
            # Correct for where the object actually hangs relative to the TCP.
            mug = task.mug_pos()
            tcp, rot = sim.tcp_pose()
            obj_pos, _ = sim.body_pose(body)
            err = np.zeros(3)
            err[:2] = mug[:2] - obj_pos[:2]
            if upright:
                z_release = rim + self._below - 0.035
            else:
                z_release = rim + 0.035 + (tcp[2] - self.task.object_lowest_z())
            target = np.array([tcp[0] + err[0], tcp[1] + err[1], z_release])
            return [Segment(np.array([target[0], target[1], tcp[2]]), rot, 1.0, 4),
                    Segment(target, rot, 1.0, int(8 * speed)),
                    Segment(target, rot, 1.0, 2),
                    Segment(target, rot, 0.0, 5),
                    Segment(target + np.array([0.0, 0.0, 0.10]), rot, 0.0, 10),
                    Segment(target + np.array([0.0, 0.0, 0.10]), rot, 0.0, 16)]

        yield grasp
        yield carry
        yield place


def episode_rngs(seed: int) -> tuple[np.random.Generator, np.random.Generator]:
    """(layout rng, demonstrator rng) for an episode seed (the env uses the same streams)."""
    return np.random.default_rng([int(seed), 0]), np.random.default_rng([int(seed), 1])


def run_demo(task: Task, seed: int, behaviour: str | None = None, max_steps: int | None = None,
             grasp: str = "centre") -> dict:
    """Reset ``task`` from ``seed`` and run the scripted demonstrator without rendering.
    Returns {"subgoals", "success", "steps", "actions" ((T, 10) float)} — the same episode
    ``AbaSimEnv`` gives for that seed."""
    layout_rng, demo_rng = episode_rngs(seed)
    task.reset(layout_rng)
    task.update()
    demo = make_demonstrator(task, demo_rng, behaviour, grasp)
    limit = max_steps or task.max_steps
    actions = []
    while not demo.finished and task.sim.step_count < limit:
        actions.append(demo.act())
        task.sim.step(actions[-1])
        task.update()
    return {"subgoals": dict(task.subgoals), "success": task.success(), "steps": task.sim.step_count,
            "actions": np.array(actions)}


def make_demonstrator(task: Task, rng: np.random.Generator, behaviour: str | None = None,
                      grasp: str = "centre") -> Demonstrator:
    """The scripted demonstrator for ``task``; ``behaviour`` overrides the object's
    category (sweep-trash) or mode (object-in-cup); ``grasp``: the cup demonstrator's
    (:data:`GRASPS`; sweep-trash has only ``centre``), ValueError from :func:`check_grasp`."""
    check_grasp(task.name, grasp)
    if isinstance(task, SweepTrash):
        return SweepDemonstrator(task, rng, category=behaviour)
    if isinstance(task, ObjectInCup):
        return CupDemonstrator(task, rng, mode=behaviour, grasp=grasp)
    raise TypeError(f"no demonstrator for {type(task).__name__}")
