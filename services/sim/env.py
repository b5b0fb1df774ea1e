"""``AbaSimEnv``: a gymnasium environment for one task and condition.

Observation (dict):

* ``images``: {"front": (H, W, 3) uint8, "wrist": (H, W, 3) uint8} RGB, H = W = ``image_size``
* ``segmentation``: {"front": (H, W) uint8, "wrist": (H, W) uint8} label ids (``env.labels``),
  empty when ``render_segmentation=False``
* ``proprio``: (10,) float32 — TCP position (m), rot6d, gripper width (m); ``aba_proto.spaces``
* ``sim_time``: float, seconds since reset; ``step``: int, control steps since reset

Action: (10,) float32 absolute TCP target + gripper command (``aba_proto.spaces``), one per
control step (10 Hz). A non-finite action is rejected (previous target held, ``info``'s
``action_rejected`` gives the reason); out-of-range values are clipped.

``reward`` is 1.0 on the step the task succeeds, else 0.0; ``terminated`` when every sub-goal
holds; ``truncated`` at the task's step limit. ``info["subgoals"]`` gives the sub-goal status.
The same seed gives a bit-identical episode for the same action sequence.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from aba_domain.catalog import Catalog, CatalogError, check_task, resolve_catalog
from aba_proto import spaces

from .core import WORKSPACE_HI, WORKSPACE_LO, Simulation
from .scene import build_scene
from .scripted import Demonstrator, episode_rngs, make_demonstrator
from .sensors import CAMERAS, CameraRig
from .tasks import TASK_CLASSES, Task

log = logging.getLogger(__name__)


class AbaSimEnv(gym.Env):
    """One task + condition on the simulated Panda (see module docstring for spaces)."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": spaces.CONTROL_HZ}

    def __init__(self, task: str, condition: str, image_size: int = 96,
                 catalog: Catalog | Path | str | list[Path] | None = None, render_segmentation: bool = True,
                 max_steps: int | None = None, render_mode: str | None = "rgb_array") -> None:
        check_task(task)
        self.catalog = resolve_catalog(catalog)
        self.condition = self.catalog.condition(condition, task)
        if image_size < 8 or image_size > 640:
            raise CatalogError(f"image_size must be in 8…640, got {image_size}")
        self.task_name = task
        self.image_size = int(image_size)
        self.obj = self.catalog.objects[self.condition.object]
        self.background = self.catalog.backgrounds[self.condition.background]
        self.scene = build_scene(task, self.obj, self.background, self.catalog)
        self.sim = Simulation(self.scene)
        self.task: Task = TASK_CLASSES[task](self.sim)
        self.max_steps = int(max_steps or self.task.max_steps)
        self.render_segmentation = render_segmentation
        self.render_mode = render_mode
        self.rig = CameraRig(self.scene.model, self.scene.geom_label, self.image_size,
                             segmentation=render_segmentation)
        self.labels: dict[int, str] = dict(self.scene.labels)
        h = w = self.image_size
        img = gym.spaces.Box(0, 255, (h, w, 3), np.uint8)
        seg = gym.spaces.Box(0, 255, (h, w), np.uint8)
        self.observation_space = gym.spaces.Dict({
            "images": gym.spaces.Dict({c: img for c in CAMERAS}),
            "segmentation": gym.spaces.Dict({c: seg for c in CAMERAS} if render_segmentation else {}),
            "proprio": gym.spaces.Box(-np.inf, np.inf, (spaces.PROPRIO_DIM,), np.float32),
            "sim_time": gym.spaces.Box(0.0, np.inf, (), np.float64),
            "step": gym.spaces.Discrete(self.max_steps + 1),
        })
        lo = np.concatenate([WORKSPACE_LO, -np.ones(6), [0.0]]).astype(np.float32)
        hi = np.concatenate([WORKSPACE_HI, np.ones(6), [1.0]]).astype(np.float32)
        self.action_space = gym.spaces.Box(lo, hi, (spaces.ACTION_DIM,), np.float32)
        self.seed_value: int | None = None
        self._rejected = 0
        self._clipped = 0

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(0, 2**31 - 1))
        self.seed_value = int(seed)
        layout_rng, self._demo_rng = episode_rngs(self.seed_value)
        self.task.reset(layout_rng)
        self.task.update()
        self._rejected = self._clipped = 0
        obs = self._observe()
        return obs, self._info(None)

    def step(self, action: Any) -> tuple[dict, float, bool, bool, dict]:
        if self.seed_value is None:
            raise RuntimeError("call reset() before step()")
        checked = self.sim.step(action)
        self._rejected += checked.rejected is not None
        self._clipped += checked.clipped
        was = self.task.success()
        self.task.update()
        success = self.task.success()
        obs = self._observe()
        terminated = success
        truncated = self.sim.step_count >= self.max_steps and not terminated
        reward = 1.0 if success and not was else 0.0
        return obs, reward, terminated, truncated, self._info(checked)

    def render(self) -> np.ndarray:
        """Front camera RGB (H, W, 3) uint8 of the current state."""
        return self.rig.render_rgb(self.sim.data, "front")

    def close(self) -> None:
        self.rig.close()

    # ------------------------------------------------------------------ helpers
    def _observe(self) -> dict[str, Any]:
        images, seg = self.rig.render(self.sim.data)
        return {"images": images, "segmentation": seg, "proprio": self.sim.proprio(),
                "sim_time": self.sim.time, "step": self.sim.step_count}

    def _info(self, checked: Any) -> dict[str, Any]:
        return {
            "task": self.task_name, "condition": self.condition.name, "step": self.sim.step_count,
            "subgoals": dict(self.task.subgoals), "success": self.task.success(),
            "action_rejected": None if checked is None else checked.rejected,
            "action_clipped": False if checked is None else checked.clipped,
        }

    def demonstrator(self, behaviour: str | None = None, grasp: str = "centre") -> Demonstrator:
        """A scripted demonstrator for the current episode (call right after ``reset``);
        ``behaviour`` overrides the object's category / mode, ``grasp`` is the cup demonstrator's
        (``GRASPS`` in ``scripted``). Its noise is seeded by the episode seed."""
        if self.seed_value is None:
            raise RuntimeError("call reset() before demonstrator()")
        return make_demonstrator(self.task, self._demo_rng, behaviour, grasp)

    def _why(self, subgoal: str) -> str:
        why = self.task.why_not(subgoal)
        return f"{subgoal} ({why})" if why else subgoal

    def episode_summary(self) -> dict[str, Any]:
        """Sub-goal results and success of the episode so far (usually called at its end)."""
        subgoals = dict(self.task.subgoals)
        failed = [k for k, v in subgoals.items() if not v]
        summary: dict[str, Any] = {
            "task": self.task_name, "condition": self.condition.name, "object": self.obj.name,
            "label": self.obj.label, "behaviour": self.obj.behaviour, "split": self.condition.split,
            "seed": self.seed_value, "steps": self.sim.step_count, "subgoals": subgoals,
            "success": self.task.success(),
            "reason": "" if not failed else "sub-goal(s) not reached: " + ", ".join(self._why(k) for k in failed),
            "actions_rejected": self._rejected, "actions_clipped": self._clipped,
            "layout": self.task.layout,
        }
        release = getattr(self.task, "release", None)
        if release is not None:
            summary["release"] = release
        final = getattr(self.task, "final", None)
        if final is not None:
            summary["final"] = final
        if hasattr(self.task, "fraction_correct"):
            summary["fraction_correct"] = self.task.fraction_correct
        return summary
