"""Action and proprioception vectors: the one place that defines their layout.

Both vectors describe the robot's *tool centre point* (TCP): a site between the fingertips of
the Franka Panda's parallel gripper. Positions are in the world frame (metres; x away from the robot
base, z up, the table top is the plane z = 0 — ``services.sim.scene.TABLE_TOP_Z``), rotations are the "6D" representation of Zhou et al. (2019): the
first two columns of the 3×3 rotation matrix that maps TCP-frame vectors to world-frame vectors,
concatenated column-major as ``[R[:,0], R[:,1]]``. The TCP frame's z axis points out of the
fingertips (the approach direction) and its y axis joins the two fingers.

Action, shape ``(ACTION_DIM,) = (10,)``, float32 — an *absolute* target for the TCP:

====== =============== ===========================================================
index  name            meaning
====== =============== ===========================================================
0:3    pos             TCP target position, world frame, metres
3:9    rot6d           TCP target orientation, 6D representation, world frame
9      gripper         gripper command: 0.0 = fully open, 1.0 = fully closed
====== =============== ===========================================================

Proprioception, shape ``(PROPRIO_DIM,) = (10,)``, float32 — the measured TCP state:

====== =============== ===========================================================
index  name            meaning
====== =============== ===========================================================
0:3    pos             TCP position, world frame, metres
3:9    rot6d           TCP orientation, 6D representation, world frame
9      gripper_width   distance between the finger pads, metres (0 … ~0.08)
====== =============== ===========================================================

An ActionChunk is ``(T, ACTION_DIM)``: T consecutive targets, one per control step (10 Hz).
"""

from __future__ import annotations

import numpy as np

ACTION_DIM = 10
PROPRIO_DIM = 10
CONTROL_HZ = 10.0

ACTION_FIELDS: dict[str, slice] = {"pos": slice(0, 3), "rot6d": slice(3, 9), "gripper": slice(9, 10)}
PROPRIO_FIELDS: dict[str, slice] = {"pos": slice(0, 3), "rot6d": slice(3, 9), "gripper_width": slice(9, 10)}


def matrix_to_rot6d(rot: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices → (..., 6) 6D representation (first two columns)."""
    rot = np.asarray(rot)
    return np.concatenate([rot[..., :, 0], rot[..., :, 1]], axis=-1)


def rot6d_to_matrix(r6: np.ndarray) -> np.ndarray:
    """(..., 6) 6D representation → (..., 3, 3) rotation matrices, by Gram–Schmidt.

    Robust to unnormalised input (e.g. a network's output); raises ``ValueError`` when the
    two columns are (nearly) parallel or zero, which has no rotation.
    """
    r6 = np.asarray(r6, dtype=np.float64)
    a, b = r6[..., 0:3], r6[..., 3:6]
    na = np.linalg.norm(a, axis=-1, keepdims=True)
    if np.any(na < 1e-9):
        raise ValueError("rot6d first column is zero")
    x = a / na
    b = b - np.sum(x * b, axis=-1, keepdims=True) * x
    nb = np.linalg.norm(b, axis=-1, keepdims=True)
    if np.any(nb < 1e-9):
        raise ValueError("rot6d columns are parallel")
    y = b / nb
    z = np.cross(x, y)
    return np.stack([x, y, z], axis=-1)


def embedding_to_act(z_hat: np.ndarray, z: np.ndarray, current_proprio: bool) -> np.ndarray:
    """The embedding history (To, D) a plan is made from on an intervened step: the retrieved
    ``z_hat`` (float32, a copy), its last PROPRIO_DIM columns (the policy embedding ends with the
    normalised proprioception) replaced by those of the observation's own ``z`` under
    ``current_proprio`` (the ablation ``--splice-proprio``)."""
    z_in = np.asarray(z_hat, np.float32).copy()
    if current_proprio:
        z_in[:, -PROPRIO_DIM:] = np.asarray(z)[:, -PROPRIO_DIM:]
    return z_in
