"""The physics core: one compiled scene, the Panda controller, and the 10 Hz action interface.

A control step takes an action laid out as ``aba_proto.spaces`` defines it — TCP target
position (3, world, m), rot6d (6) and gripper command (0 open … 1 closed) — validates it (a
non-finite or malformed action is rejected and the previous target held, with a logged reason;
out-of-range values are clipped to ``WORKSPACE_LO … WORKSPACE_HI`` and [0, 1]), solves
differential IK for the arm joint targets, and runs ``SUBSTEPS`` physics steps of
``PHYSICS_DT`` while interpolating the position-actuator targets.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import mujoco
import numpy as np

from aba_proto import spaces

from .robot import ARM_JOINTS, FINGER_JOINTS, FINGER_OPEN, FINGER_OVERCLOSE, HOME_QPOS, PandaController
from .scene import PHYSICS_DT, TABLE_TOP_Z, Scene

log = logging.getLogger(__name__)

CONTROL_DT = 1.0 / spaces.CONTROL_HZ  # s
SUBSTEPS = round(CONTROL_DT / PHYSICS_DT)  # physics steps per control step (50)
#: The TCP target box (world frame, m); actions outside it are clipped onto it.
WORKSPACE_LO = np.array([0.25, -0.40, TABLE_TOP_Z + 0.004])
WORKSPACE_HI = np.array([0.80, 0.40, TABLE_TOP_Z + 0.55])


@dataclass(frozen=True)
class ActionCheck:
    """A validated action: TCP target (pos (3,), rot (3, 3)), gripper in [0, 1], and what happened."""

    pos: np.ndarray
    rot: np.ndarray
    gripper: float
    clipped: bool
    rejected: str | None  # reason, when the action was not applied


def check_action(action: object) -> ActionCheck | str:
    """Validate and clip an action; returns the reason string when it must be rejected."""
    try:
        a = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError):
        return "action is not numeric"
    if a.shape != (spaces.ACTION_DIM,):
        return f"action shape {a.shape} != ({spaces.ACTION_DIM},)"
    if not np.all(np.isfinite(a)):
        bad = [i for i in range(a.size) if not np.isfinite(a[i])]
        return f"action has non-finite values at indices {bad}"
    pos = a[spaces.ACTION_FIELDS["pos"]]
    grip = float(a[spaces.ACTION_FIELDS["gripper"]][0])
    try:
        rot = spaces.rot6d_to_matrix(a[spaces.ACTION_FIELDS["rot6d"]])
    except ValueError as exc:
        return f"action rot6d is degenerate ({exc})"
    pos_c = np.clip(pos, WORKSPACE_LO, WORKSPACE_HI)
    grip_c = min(max(grip, 0.0), 1.0)
    clipped = bool(np.any(pos_c != pos) or grip_c != grip)
    return ActionCheck(pos=pos_c, rot=rot, gripper=grip_c, clipped=clipped, rejected=None)


def make_action(pos: np.ndarray, rot: np.ndarray, gripper: float) -> np.ndarray:
    """Assemble an action (10,) float32 from a TCP target and a gripper command."""
    out = np.empty(spaces.ACTION_DIM, dtype=np.float32)
    out[spaces.ACTION_FIELDS["pos"]] = pos
    out[spaces.ACTION_FIELDS["rot6d"]] = spaces.matrix_to_rot6d(np.asarray(rot))
    out[spaces.ACTION_FIELDS["gripper"]] = gripper
    return out


class Simulation:
    """A scene's ``MjModel``/``MjData`` plus the TCP controller."""

    def __init__(self, scene: Scene) -> None:
        self.scene = scene
        self.model = scene.model
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.arm_qadr = np.array([m.jnt_qposadr[m.joint(j).id] for j in ARM_JOINTS])
        self.finger_qadr = np.array([m.jnt_qposadr[m.joint(j).id] for j in FINGER_JOINTS])
        self.arm_act = np.array([i for i in range(m.nu) if m.actuator_trnid[i, 0] in
                                 [m.joint(j).id for j in ARM_JOINTS]])
        self.finger_act = np.array([i for i in range(m.nu) if i not in self.arm_act])
        self.tcp_site = m.site("tcp").id
        self.controller = PandaController(m.body("robot_base").pos.copy())
        self.pad_geoms = (m.geom("pad_l").id, m.geom("pad_r").id)
        self._state_spec = mujoco.mjtState.mjSTATE_INTEGRATION
        self.last_target: tuple[np.ndarray, np.ndarray, float] | None = None
        self.step_count = 0

    # ------------------------------------------------------------------ state
    @property
    def time(self) -> float:
        return float(self.data.time)

    def reset(self, q_arm: np.ndarray = HOME_QPOS, gripper: float = 0.0) -> None:
        """Reset everything; arm at ``q_arm`` (7,) rad, fingers at the gripper command."""
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self.arm_qadr] = q_arm
        self.data.ctrl[self.arm_act] = q_arm
        width = FINGER_OPEN * (1.0 - gripper)
        self.data.qpos[self.finger_qadr] = width
        self.data.ctrl[self.finger_act] = self._finger_ctrl(gripper)
        mujoco.mj_forward(self.model, self.data)
        pos, rot = self.tcp_pose()
        self.last_target = (pos, rot, gripper)
        self.step_count = 0

    def get_state(self) -> np.ndarray:
        state = np.empty(mujoco.mj_stateSize(self.model, self._state_spec))
        mujoco.mj_getState(self.model, self.data, state, self._state_spec)
        return state

    def set_state(self, state: np.ndarray) -> None:
        mujoco.mj_setState(self.model, self.data, state, self._state_spec)
        mujoco.mj_forward(self.model, self.data)

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Measured TCP position (3,) m and rotation (3, 3), world frame."""
        return self.data.site_xpos[self.tcp_site].copy(), self.data.site_xmat[self.tcp_site].reshape(3, 3).copy()

    def gripper_width(self) -> float:
        """Distance between the finger pads (m)."""
        return float(np.sum(self.data.qpos[self.finger_qadr]))

    def proprio(self) -> np.ndarray:
        """Proprioception (10,) float32: TCP pos, rot6d, gripper width (``aba_proto.spaces``)."""
        pos, rot = self.tcp_pose()
        out = np.empty(spaces.PROPRIO_DIM, dtype=np.float32)
        out[spaces.PROPRIO_FIELDS["pos"]] = pos
        out[spaces.PROPRIO_FIELDS["rot6d"]] = spaces.matrix_to_rot6d(rot)
        out[spaces.PROPRIO_FIELDS["gripper_width"]] = self.gripper_width()
        return out

    def body_pose(self, body: int) -> tuple[np.ndarray, np.ndarray]:
        """Body position (3,) and rotation (3, 3), world frame."""
        return self.data.xpos[body].copy(), self.data.xmat[body].reshape(3, 3).copy()

    def set_free_body(self, body: int, pos: np.ndarray, quat: np.ndarray) -> None:
        """Place a free body (its joint's qpos) and zero its velocity."""
        jnt = self.model.body_jntadr[body]
        qa, da = self.model.jnt_qposadr[jnt], self.model.jnt_dofadr[jnt]
        self.data.qpos[qa:qa + 3] = pos
        self.data.qpos[qa + 3:qa + 7] = quat
        self.data.qvel[da:da + 6] = 0.0

    def touching(self, geoms_a: set[int] | tuple[int, ...], geoms_b: set[int]) -> bool:
        """Whether any geom of ``geoms_a`` is in contact with any of ``geoms_b``."""
        d = self.data
        for i in range(d.ncon):
            g1, g2 = d.contact[i].geom1, d.contact[i].geom2
            if (g1 in geoms_a and g2 in geoms_b) or (g2 in geoms_a and g1 in geoms_b):
                return True
        return False

    # ------------------------------------------------------------------ control
    @staticmethod
    def _finger_ctrl(gripper: float) -> float:
        return FINGER_OPEN - gripper * (FINGER_OPEN + FINGER_OVERCLOSE)

    def physics(self, n: int) -> None:
        """Advance ``n`` physics steps with the current actuator targets."""
        for _ in range(n):
            mujoco.mj_step(self.model, self.data)

    def step(self, action: object) -> ActionCheck:
        """One control step (``CONTROL_DT`` s). Returns the validated action; a rejected action
        (``.rejected`` set) holds the previous target."""
        checked = check_action(action)
        if isinstance(checked, str):
            log.warning("action rejected at step %d: %s; holding the previous target", self.step_count, checked)
            assert self.last_target is not None
            pos, rot, grip = self.last_target
            checked = ActionCheck(pos=pos, rot=rot, gripper=grip, clipped=False, rejected=checked)
        elif checked.clipped:
            log.debug("action clipped at step %d", self.step_count)
        self.last_target = (checked.pos, checked.rot, checked.gripper)
        q_prev = self.data.ctrl[self.arm_act].copy()
        q_goal = self.controller.solve(q_prev, checked.pos, checked.rot)
        self.data.ctrl[self.finger_act] = self._finger_ctrl(checked.gripper)
        backup = self.get_state()
        for i in range(SUBSTEPS):
            a = (i + 1) / SUBSTEPS
            self.data.ctrl[self.arm_act] = (1.0 - a) * q_prev + a * q_goal
            mujoco.mj_step(self.model, self.data)
        if not (np.all(np.isfinite(self.data.qpos)) and np.all(np.isfinite(self.data.qvel))):
            log.error("physics diverged at step %d; restoring the previous state", self.step_count)
            self.set_state(backup)
            self.data.ctrl[self.arm_act] = q_prev
        self.step_count += 1
        return checked
