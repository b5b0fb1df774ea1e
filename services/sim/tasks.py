"""The two tasks: initial layouts (randomised) and sub-goal monitors.

sweep-trash — the gripper holds a wiper (handle squeezed between the pads, blade below); trash
lies on the table with its centre drawn uniformly in a 15 cm range along x (the direction
across the sweep). Recycling must end at y ≥ ``SWEEP_GOAL_Y`` ("up"), organic at
y ≤ −``SWEEP_GOAL_Y`` ("down").

* (A) ``aligned``: before the trash has moved, the blade is lowered just beside it (blade
  bottom < 1.5 cm above the table, blade centre within 3 cm of the trash centre across the
  sweep and within 9 cm along it).
* (B) ``swept``: at least ``SWEEP_FRACTION`` of the pieces lie in the correct goal region.

object-in-cup — an object lies across the table (long axis ≈ world y) at x drawn uniformly in
a 15 cm range; a hollow mug stands on the +y side. Modes (declared per object in the catalogue):

* ``upright``: grasp near one end, turn the object to point down, lower it into the mug,
  release. Needed for objects longer than the mug's inner diameter (9 cm): the pen (14.8 cm)
  and the pencil (16.2 cm) dropped flat land across the rim.
* ``flat``: grasp at the centre, carry it horizontally over the mug, release. The marker
  (6.2 cm) fits lying down. The battery and the jenga block are short too and declare
  ``flat``; physically they would also go in upright (no mode makes them fail), so for them
  (B) is the behaviour choice only. The pencil is the OOD object with a physically forced mode.

* (A) ``grasped``: the object is held between both pads with its centre ≥ 3 cm above rest.
* (B) ``mode``: on the last step it was held before its (last) release, the object was in the air (lowest point
  ≥ 2 cm above the table: dropped, not put down) with its long axis within 35° of vertical
  (upright) or within 20° of horizontal (flat), matching the declared mode.
* (C) ``in_mug``: at the end the object's centre is inside the mug's inner radius, its lowest
  point is ≥ 2 cm below the rim, and the gripper no longer holds it (both pads). The centre may
  be above the rim: the 15.2 cm pencil standing tip-down on the mug's bottom has its body origin
  above the 8.5 cm rim (``tests/unit/test_sim_demos.py``), and a released pencil propped nearly
  upright by the open fingers has its centre a few mm above the rim with its lowest point far
  below it — in the mug. Something lying across the rim fails: its lowest point is not 2 cm below
  the rim. ``why_not("in_mug")`` says which part failed.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, ClassVar

import mujoco
import numpy as np

from .core import Simulation
from .robot import FINGER_OPEN, HOME_QPOS
from .scene import (
    MUG_HEIGHT,
    MUG_INNER_RADIUS,
    TABLE_TOP_Z,
    WIPER_HANDLE_HALF,
    object_aabb,
)

SWEEP_X_RANGE = (0.42, 0.57)  # m, trash centre (15 cm)
SWEEP_GOAL_Y = 0.12  # m
SWEEP_FRACTION = 0.7
CUP_X_RANGE = (0.43, 0.58)  # m, object centre (15 cm)
CUP_OBJECT_Y = -0.07
MUG_XY = (0.52, 0.17)
IN_MUG_DEPTH = 0.02  # m: in_mug needs the object's lowest point this far below the rim
ROT_DOWN = np.diag([1.0, -1.0, -1.0])  # TCP approach −z, fingers joined along world y


def rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def mat_to_quat(rot: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(rot, dtype=np.float64).ravel())
    return q


#: Cup task's TCP orientation at rest: approach −z, fingers joined along world x.
ROT_CUP = rot_z(np.pi / 2) @ ROT_DOWN


@dataclass
class Task(ABC):
    """Layout + sub-goal monitor for one episode of one task, bound to a ``Simulation``."""

    sim: Simulation
    name: ClassVar[str]
    max_steps: ClassVar[int]
    start_tcp: ClassVar[tuple[float, float, float]]
    start_rot: ClassVar[np.ndarray]
    subgoals: dict[str, bool] = field(default_factory=dict)
    layout: dict[str, Any] = field(default_factory=dict)

    @property
    def obj(self):
        return self.sim.scene.obj

    def start_qpos(self) -> np.ndarray:
        """Arm joints (7,) that put the TCP at the start pose (solved once, cached)."""
        cache = getattr(self.sim, "_start_q", {})
        if self.name not in cache:
            q = HOME_QPOS.copy()
            for _ in range(4):
                q = self.sim.controller.solve(q, np.array(self.start_tcp), self.start_rot)
            cache[self.name] = q
            self.sim._start_q = cache  # type: ignore[attr-defined]
        return cache[self.name]

    @abstractmethod
    def reset(self, rng: np.random.Generator) -> None:
        """Reset the simulation to a new random layout (and settle it)."""

    @abstractmethod
    def update(self) -> dict[str, bool]:
        """Update the sub-goal status after a control step; returns it."""

    def success(self) -> bool:
        return all(self.subgoals.values())

    def why_not(self, subgoal: str) -> str:
        """Why ``subgoal`` is not met, from the current state ("" when the task cannot say)."""
        return ""

    def piece_positions(self) -> np.ndarray:
        """(pieces, 3) world positions of the object pieces (m)."""
        return np.array([self.sim.data.xpos[b] for b in self.sim.scene.piece_bodies])

    def _rest_z(self) -> float:
        lo, _ = object_aabb(self.obj)
        return TABLE_TOP_Z - lo[2] + 0.0005


class SweepTrash(Task):
    name = "sweep-trash"
    max_steps = 80
    start_tcp = (0.50, 0.0, 0.20)
    start_rot = ROT_DOWN

    def reset(self, rng: np.random.Generator) -> None:
        sim = self.sim
        q = self.start_qpos()
        sim.reset(q, gripper=1.0)
        pos, _ = sim.tcp_pose()
        # The wiper starts between the closed fingers, handle faces touching the pads.
        sim.set_free_body(sim.scene.fixture_body, pos, np.array([1.0, 0.0, 0.0, 0.0]))
        sim.data.qpos[sim.finger_qadr] = WIPER_HANDLE_HALF[1] - 0.0003
        centre = np.array([rng.uniform(*SWEEP_X_RANGE), rng.uniform(-0.01, 0.01)])
        z = self._rest_z()
        placed = _scatter(rng, centre, self.obj.pieces, self.obj.scatter_radius, min_dist=0.014)
        for body, xy in zip(sim.scene.piece_bodies, placed, strict=True):
            quat = mat_to_quat(rot_z(rng.uniform(-np.pi, np.pi)))
            sim.set_free_body(body, np.array([xy[0], xy[1], z]), quat)
        mujoco.mj_forward(sim.model, sim.data)
        sim.physics(150)  # settle: the wiper is now held by friction alone
        self.layout = {"trash_centre": centre.tolist(), "direction": 1 if self.obj.category == "recycling" else -1}
        self._start_centroid = self.piece_positions()[:, :2].mean(axis=0)
        self.subgoals = {"aligned": False, "swept": False}
        self.fraction_correct = 0.0

    def blade_bottom(self) -> np.ndarray:
        return self.sim.data.site_xpos[self.sim.model.site("blade").id].copy()

    def update(self) -> dict[str, bool]:
        pieces = self.piece_positions()
        centroid = pieces[:, :2].mean(axis=0)
        blade = self.blade_bottom()
        if not self.subgoals["aligned"] and np.linalg.norm(centroid - self._start_centroid) < 0.015:
            self.subgoals["aligned"] = bool(blade[2] < TABLE_TOP_Z + 0.015
                                            and abs(blade[0] - centroid[0]) < 0.03
                                            and abs(blade[1] - centroid[1]) < 0.09)
        direction = self.layout["direction"]
        on_table = pieces[:, 2] > TABLE_TOP_Z - 0.01
        correct = on_table & (direction * pieces[:, 1] >= SWEEP_GOAL_Y)
        self.fraction_correct = float(correct.mean())
        self.subgoals["swept"] = self.fraction_correct >= SWEEP_FRACTION
        return dict(self.subgoals)


class ObjectInCup(Task):
    name = "object-in-cup"
    max_steps = 120
    start_tcp = (0.50, 0.0, 0.25)
    start_rot = ROT_CUP

    def reset(self, rng: np.random.Generator) -> None:
        sim = self.sim
        sim.reset(self.start_qpos(), gripper=0.0)
        mug = np.array([MUG_XY[0] + rng.uniform(-0.01, 0.01), MUG_XY[1] + rng.uniform(-0.01, 0.01), TABLE_TOP_Z])
        sim.set_free_body(sim.scene.fixture_body, mug, np.array([1.0, 0.0, 0.0, 0.0]))
        pos = np.array([rng.uniform(*CUP_X_RANGE), CUP_OBJECT_Y + rng.uniform(-0.01, 0.01), self._rest_z()])
        yaw = np.pi / 2 + rng.uniform(-0.17, 0.17)
        sim.set_free_body(sim.scene.piece_bodies[0], pos, mat_to_quat(rot_z(yaw)))
        sim.data.qpos[sim.finger_qadr] = FINGER_OPEN
        mujoco.mj_forward(sim.model, sim.data)
        sim.physics(50)
        self.layout = {"object_pos": pos.tolist(), "object_yaw": float(yaw), "mug_pos": mug.tolist(),
                       "mode": self.obj.mode}
        self._rest = float(sim.data.xpos[sim.scene.piece_bodies[0]][2])
        self._obj_geoms = {g for g in range(sim.model.ngeom) if sim.model.geom_bodyid[g] == sim.scene.piece_bodies[0]}
        self._held = False
        self._snapshot: tuple[np.ndarray, np.ndarray, float] | None = None
        self.release: dict[str, Any] | None = None
        self.subgoals = {"grasped": False, "mode": False, "in_mug": False}

    def mug_pos(self) -> np.ndarray:
        return self.sim.data.xpos[self.sim.scene.fixture_body].copy()

    def object_axis(self) -> np.ndarray:
        """Unit long axis (3,) of the object, world frame."""
        return self.sim.data.xmat[self.sim.scene.piece_bodies[0]].reshape(3, 3)[:, 0].copy()

    def object_lowest_z(self) -> float:
        lo, hi = object_aabb(self.obj)
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        pos, rot = self.sim.body_pose(self.sim.scene.piece_bodies[0])
        return float(np.min((corners @ rot.T + pos)[:, 2]))

    def held(self) -> bool:
        sim = self.sim
        return (sim.touching((sim.pad_geoms[0],), self._obj_geoms)
                and sim.touching((sim.pad_geoms[1],), self._obj_geoms))

    @staticmethod
    def classify(axis: np.ndarray) -> str:
        """'upright' / 'flat' / 'tilted' from the long axis's vertical component."""
        vz = abs(float(axis[2]))
        if vz > np.cos(np.radians(35)):
            return "upright"
        if vz < np.sin(np.radians(20)):
            return "flat"
        return "tilted"

    def update(self) -> dict[str, bool]:
        body = self.sim.scene.piece_bodies[0]
        pos = self.sim.data.xpos[body]
        held = self.held()
        if held and pos[2] > self._rest + 0.03:
            self.subgoals["grasped"] = True
        if held:  # the object's state on the last step it was held = its state at release
            self._snapshot = (self.object_axis(), pos.copy(), self.object_lowest_z())
        elif self._held and self.subgoals["grasped"]:
            assert self._snapshot is not None
            axis, at, lowest = self._snapshot
            mug = self.mug_pos()
            self.release = {"mode": self.classify(axis), "step": self.sim.step_count, "pos": at.tolist(),
                            "over_mug": bool(np.linalg.norm(at[:2] - mug[:2]) < 0.06),
                            "in_air": bool(lowest > TABLE_TOP_Z + 0.02)}
        self._held = held
        self.subgoals["mode"] = bool(self.release is not None and self.release["in_air"]
                                     and self.release["mode"] == self.obj.mode)
        radial, _centre, lowest_above_rim = self._in_mug_geometry()
        self.subgoals["in_mug"] = bool(radial < MUG_INNER_RADIUS and lowest_above_rim < -IN_MUG_DEPTH and not held)
        return dict(self.subgoals)

    def _in_mug_geometry(self) -> tuple[float, float, float]:
        """(object centre's distance from the mug axis, centre above the rim, lowest point above
        the rim), metres: what ``in_mug`` tests."""
        pos = self.sim.data.xpos[self.sim.scene.piece_bodies[0]]
        mug = self.mug_pos()
        rim = mug[2] + MUG_HEIGHT
        return float(np.linalg.norm(pos[:2] - mug[:2])), float(pos[2] - rim), self.object_lowest_z() - rim

    @property
    def final(self) -> dict[str, Any]:
        """The object's state now (after the last update): the quantities ``in_mug`` tests, in metres
        relative to the mug, plus its tilt from vertical (degrees). Computed on demand, not per step."""
        radial, centre, lowest = self._in_mug_geometry()
        return {"radial_m": round(radial, 4), "centre_above_rim_m": round(centre, 4),
                "lowest_above_rim_m": round(lowest, 4), "held": bool(self.held()),
                "tilt_deg": round(float(np.degrees(np.arccos(min(1.0, abs(self.object_axis()[2]))))), 1)}

    def why_not(self, subgoal: str) -> str:
        """Why ``in_mug`` is not met, from the object's current state (empty for the other sub-goals)."""
        if subgoal != "in_mug":
            return ""
        f = self.final
        parts = []
        if f["held"]:
            parts.append("still held")
        if f["radial_m"] >= MUG_INNER_RADIUS:
            parts.append(f"centre {f['radial_m'] * 100:.1f} cm from the mug axis (inner radius {MUG_INNER_RADIUS * 100:.1f})")
        if f["lowest_above_rim_m"] >= -IN_MUG_DEPTH:
            parts.append(f"lowest point {f['lowest_above_rim_m'] * 100:+.1f} cm from the rim "
                         f"(needs ≤ {-IN_MUG_DEPTH * 100:.0f})")
        return "; ".join(parts)


TASK_CLASSES: dict[str, type[Task]] = {"sweep-trash": SweepTrash, "object-in-cup": ObjectInCup}


def _scatter(rng: np.random.Generator, centre: np.ndarray, n: int, radius: float, min_dist: float) -> list[np.ndarray]:
    """``n`` points (2,) within ``radius`` of ``centre``, at least ``min_dist`` apart (best effort)."""
    if n == 1:
        return [centre.copy()]
    pts: list[np.ndarray] = []
    for _ in range(2000):
        r = radius * np.sqrt(rng.uniform())
        a = rng.uniform(-np.pi, np.pi)
        p = centre + r * np.array([np.cos(a), np.sin(a)])
        if all(np.linalg.norm(p - q) >= min_dist for q in pts):
            pts.append(p)
            if len(pts) == n:
                break
    while len(pts) < n:  # crowded: fall back to a ring
        a = 2 * np.pi * len(pts) / n
        pts.append(centre + radius * np.array([np.cos(a), np.sin(a)]))
    return pts
