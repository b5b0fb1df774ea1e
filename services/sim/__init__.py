"""Simulation core: the Franka Panda scenes, tasks, sensors, scripted demonstrator and data collection.

Rendering is headless: ``MUJOCO_GL`` defaults to ``egl`` (set before MuJoCo is first imported).
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
