"""Colours (0…1 RGB) of the scene parts that are not catalogue entries: the simulator builds its
scenes with them and the matcher's RGB-only segmentation models them, so they are written once.

Catalogue objects and backgrounds carry their own colours (``catalog.toml``).
"""

from __future__ import annotations

#: the Panda's visual meshes (gymnasium-robotics' kitchen_franka ``assets.xml``: rgba .95 .99 .92)
ROBOT_RGB = (0.95, 0.99, 0.92)
WIPER_HANDLE_RGB = (0.15, 0.35, 0.75)  # handle and neck
WIPER_BLADE_RGB = (0.12, 0.12, 0.12)
MUG_RGB = (0.20, 0.55, 0.60)
#: the floor plane under the table
FLOOR_RGB = (0.22, 0.22, 0.24)
#: the skybox gradient, top (rgb1) to bottom (rgb2)
SKY_RGB = ((0.62, 0.65, 0.68), (0.30, 0.32, 0.35))
#: two shades between the sky's ends, as the software renderer draws the gradient
SKY_MID_RGB = ((0.46, 0.485, 0.515), (0.38, 0.40, 0.43))
#: MuJoCo's specular for a geom without a material (the robot, the wiper) and the mug's material
DEFAULT_SPECULAR = 0.5
