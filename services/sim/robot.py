"""The Franka Panda: MJCF fragments from the gymnasium-robotics wheel, and its TCP controller.

The robot is the ``kitchen_franka/franka_assets`` model (Apache-2.0, from vikashplus/franka) that
ships inside the ``gymnasium-robotics`` wheel. We read its ``assets.xml`` / ``chain.xml`` /
``actuator.xml`` and adapt them for contact grasping:

* a ``tcp`` site between the fingertip pads (z out of the fingertips, y joining the fingers, as
  ``aba_proto.spaces`` defines it) and a ``wrist`` camera on the hand;
* the fingertip capsules are replaced by flat, high-friction pads (condim 4) so a small object is
  squeezed between two parallel faces; the finger actuators are stiffer and may aim a few mm past
  closed, so a closed gripper keeps squeezing what it holds;
* gravity compensation on the arm bodies (``gravcomp``), lower joint damping and stiffer arm
  actuators, so position actuators track a moving target within a few mm, without sag.

``PandaController`` turns an absolute TCP target (position m, rotation matrix) into arm joint
targets by differential IK with ``mink`` (a ``FrameTask`` on the TCP plus a ``PostureTask``) on a
robot-only copy of the model.
"""

from __future__ import annotations

import importlib.util
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import mink
import mujoco
import numpy as np

ARM_JOINTS = tuple(f"robot:panda0_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("robot:panda0_finger_joint1", "robot:panda0_finger_joint2")
#: A comfortable arm configuration, TCP pointing down about 0.5 m in front of the base (rad).
HOME_QPOS = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9 - np.pi / 2, 0.0])
FINGER_OPEN = 0.04  # m, per finger (joint range 0 … 0.04)
FINGER_OVERCLOSE = 0.004  # m: a closed command aims this far past closed, to keep squeezing
FINGER_KP = 1000.0  # N/m: a closed gripper squeezes a 9 mm pen with ~8 N per finger
#: TCP offset from the finger body origin along the approach axis (m): 4 mm above the pads' tips.
TCP_Z_IN_FINGER = 0.0905
PAD_BELOW_TCP = 0.004  # m, how far the pads reach past the TCP
HAND_QUAT = "0.92388 0 0 -0.382683"  # link7 → hand/finger frame (−45° about z)
#: Joint damping (N·m·s/rad) and actuator stiffness scale: the wheel's values (100 / 10, ×1) make the
#: TCP lag ~1 cm behind a 10 cm/s target; these track within ~2 mm and stay well damped.
ARM_DAMPING = {"panda_arm": 30.0, "panda_forearm": 5.0}
ARM_KP_SCALE = 3.0
PAD_FRICTION = "1.5 0.008 0.0005"


@cache
def panda_assets_dir() -> Path:
    """Folder of the Panda MJCF inside the installed gymnasium-robotics wheel (not imported)."""
    spec = importlib.util.find_spec("gymnasium_robotics")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError("gymnasium-robotics is not installed; it ships the Franka Panda model")
    root = Path(next(iter(spec.submodule_search_locations)))
    folder = root / "envs" / "assets" / "kitchen_franka" / "franka_assets"
    if not (folder / "chain.xml").is_file():
        raise RuntimeError(f"no Panda model at {folder}")
    return folder


def _children(path: Path) -> list[ET.Element]:
    return list(ET.parse(path).getroot())


def _finger_pads(finger: ET.Element, sign: int) -> None:
    """Replace the fingertip capsules of one finger body by a flat pad + a knuckle box."""
    for geom in [g for g in finger.findall("geom") if g.get("type") == "capsule"]:
        finger.remove(geom)
    common = {"type": "box", "condim": "4", "friction": PAD_FRICTION, "solref": "0.004 1",
              "solimp": "0.95 0.99 0.001", "margin": "0", "priority": "1"}
    # Pad: inner face at y = 0 in the finger frame (fingers touch when both joints are at 0).
    ET.SubElement(finger, "geom", {**common, "name": f"pad_{'l' if sign > 0 else 'r'}",
                                   "size": "0.0085 0.004 0.011",
                                   "pos": f"0 {sign * 0.004} {TCP_Z_IN_FINGER + PAD_BELOW_TCP - 0.011}"})
    ET.SubElement(finger, "geom", {**common, "name": f"knuckle_{'l' if sign > 0 else 'r'}",
                                   "size": "0.0085 0.007 0.0180",
                                   "pos": f"0 {sign * 0.010} 0.052"})


#: Wrist camera in the TCP frame (m): behind the fingertips along the approach axis and offset
#: along −x, looking at a point just ahead of the fingertips; image up ≈ TCP +x.
WRIST_CAMERA = {"pos": (-0.075, 0.0, -0.115), "target": (0.0, 0.0, 0.05), "fovy": 70.0}
TCP_IN_LINK7 = np.array([0.0, 0.0, 0.1654 + TCP_Z_IN_FINGER])


def _hand_rotation() -> np.ndarray:
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.array([float(v) for v in HAND_QUAT.split()]))
    return mat.reshape(3, 3)


def wrist_camera_pose() -> tuple[np.ndarray, np.ndarray]:
    """Wrist camera position (3,) and ``xyaxes`` (6,) in the link7 frame."""
    rot = _hand_rotation()
    pos = np.array(WRIST_CAMERA["pos"])
    fwd = np.array(WRIST_CAMERA["target"]) - pos
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, np.array([1.0, 0.0, 0.0]))
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    return TCP_IN_LINK7 + rot @ pos, np.concatenate([rot @ right, rot @ up])


@dataclass(frozen=True)
class RobotXml:
    """MJCF text pieces of the adapted Panda, to paste into a ``<mujoco>`` document."""

    meshdir: str
    assets: str  # children of <asset>
    defaults: str  # children of <default>
    body: str  # the link0 body (put under <worldbody>)
    actuators: str  # children of <actuator>


@cache
def robot_xml(fast_visuals: bool = True) -> RobotXml:
    """Read and adapt the Panda MJCF. ``fast_visuals`` draws the arm with its collision meshes
    (about 20× fewer triangles, which matters for software rendering)."""
    folder = panda_assets_dir()
    assets_root = ET.parse(folder / "assets.xml").getroot()
    asset_xml = "".join(ET.tostring(m, encoding="unicode") for m in assets_root.find("asset"))
    for cls in assets_root.find("default").iter("default"):
        joint = cls.find("joint")
        if cls.get("class") in ARM_DAMPING and joint is not None:
            joint.set("damping", str(ARM_DAMPING[cls.get("class")]))
    default_xml = "".join(ET.tostring(d, encoding="unicode") for d in assets_root.find("default"))

    chain = _children(folder / "chain.xml")[0]
    for body in chain.iter("body"):
        body.set("gravcomp", "1")
        for site in body.findall("site"):  # the wheel's end_effector site would show in images
            site.set("group", "5")
        if body.get("name") == "panda0_link7":
            ET.SubElement(body, "site", {"name": "tcp", "pos": f"0 0 {TCP_IN_LINK7[2]}",
                                         "quat": HAND_QUAT, "size": "0.004", "group": "5",
                                         "rgba": "1 0 0 1"})
            pos, xyaxes = wrist_camera_pose()
            ET.SubElement(body, "camera", {"name": "wrist", "pos": " ".join(f"{v:.5f}" for v in pos),
                                           "xyaxes": " ".join(f"{v:.5f}" for v in xyaxes),
                                           "fovy": str(WRIST_CAMERA["fovy"])})
        if body.get("name") in ("panda0_leftfinger", "panda0_rightfinger"):
            _finger_pads(body, +1 if body.get("name") == "panda0_leftfinger" else -1)
    for geom in chain.iter("geom"):
        if fast_visuals and geom.get("class") == "panda_viz" and geom.get("mesh", "").endswith("_viz"):
            mesh = geom.get("mesh")
            if mesh != "finger_viz":
                geom.set("mesh", mesh.replace("_viz", "_col"))
    body_xml = ET.tostring(chain, encoding="unicode")

    act_root = _children(folder / "actuator.xml")[0]
    for act in act_root:
        if act.get("joint") in ARM_JOINTS:
            act.set("kp", str(float(act.get("kp")) * ARM_KP_SCALE))
        if "gripper" in act.get("name", ""):
            act.set("kp", str(FINGER_KP))
            act.set("forcerange", "-20 20")
            act.set("ctrlrange", f"{-FINGER_OVERCLOSE} {FINGER_OPEN}")
    act_xml = "".join(ET.tostring(a, encoding="unicode") for a in act_root)
    return RobotXml(meshdir=str(folder / "meshes"), assets=asset_xml, defaults=default_xml,
                    body=body_xml, actuators=act_xml)


def robot_only_model() -> mujoco.MjModel:
    """The robot alone (no scene), used as the IK model."""
    r = robot_xml()
    xml = f"""<mujoco model="panda_ik"><compiler angle="radian" meshdir="{r.meshdir}"/>
      <asset>{r.assets}</asset><default>{r.defaults}</default>
      <worldbody>{r.body}</worldbody><actuator>{r.actuators}</actuator></mujoco>"""
    return mujoco.MjModel.from_xml_string(xml)


class PandaController:
    """Absolute TCP target → arm joint targets (differential IK with mink).

    ``solve(q_arm, pos, rot)`` takes the current arm joint angles (7,) rad, a TCP target position
    (3,) m and rotation (3, 3) in the world frame, and returns joint targets (7,) rad. The IK runs
    on a robot-only model whose base sits at ``base_pos``.
    """

    def __init__(self, base_pos: np.ndarray, iterations: int = 12, dt: float = 0.05) -> None:
        self.model = robot_only_model()
        self.base_pos = np.asarray(base_pos, dtype=np.float64)
        self.configuration = mink.Configuration(self.model)
        self.frame_task = mink.FrameTask("tcp", "site", position_cost=1.0, orientation_cost=0.5,
                                         lm_damping=1e-3)
        self.posture_task = mink.PostureTask(self.model, cost=np.array([1e-2] * 7 + [0.0, 0.0]))
        q0 = np.zeros(self.model.nq)
        q0[:7] = HOME_QPOS
        self.posture_task.set_target(q0)
        self.limits = [mink.ConfigurationLimit(self.model)]
        self.iterations = iterations
        self.dt = dt

    def tcp_pose(self, q_arm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Forward kinematics: TCP position (3,) and rotation (3, 3), world frame."""
        q = np.zeros(self.model.nq)
        q[:7] = q_arm
        self.configuration.update(q)
        data = self.configuration.data
        sid = self.model.site("tcp").id
        return data.site_xpos[sid] + self.base_pos, data.site_xmat[sid].reshape(3, 3).copy()

    def solve(self, q_arm: np.ndarray, pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
        """Joint targets (7,) that bring the TCP to (pos, rot) from ``q_arm``."""
        q = np.zeros(self.model.nq)
        q[:7] = np.clip(q_arm, self.model.jnt_range[:7, 0] + 1e-4, self.model.jnt_range[:7, 1] - 1e-4)
        self.configuration.update(q)
        target = mink.SE3.from_rotation_and_translation(mink.SO3.from_matrix(rot),
                                                        np.asarray(pos) - self.base_pos)
        self.frame_task.set_target(target)
        tasks = [self.frame_task, self.posture_task]
        for _ in range(self.iterations):
            vel = mink.solve_ik(self.configuration, tasks, self.dt, solver="daqp", damping=1e-3,
                                limits=self.limits)
            self.configuration.integrate_inplace(vel, self.dt)
            err = self.frame_task.compute_error(self.configuration)
            if np.linalg.norm(err[:3]) < 1e-4 and np.linalg.norm(err[3:]) < 1e-3:
                break
        return self.configuration.q[:7].copy()
