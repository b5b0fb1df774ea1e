"""A user catalogue file adds an object and a condition that render and run a scripted episode."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from services.sim.env import AbaSimEnv

USER_TOML = """
[backgrounds.green-mat]
label = "green cutting mat"
rgba = [0.15, 0.45, 0.25, 1.0]
texture = "checker"
rgb2 = [0.12, 0.40, 0.22]

[objects.eraser]
label = "eraser"
task = "object-in-cup"
mode = "flat"
mass = 0.012
friction = [1.0, 0.005, 0.0005]
parts = [
  { shape = "box", size = [0.022, 0.011, 0.007], rgba = [0.95, 0.45, 0.55, 1] },
  { shape = "box", size = [0.008, 0.0112, 0.0072], pos = [0.016, 0, 0], rgba = [0.2, 0.3, 0.8, 1] },
]

[conditions.eraser]
task = "object-in-cup"
object = "eraser"
background = "green-mat"
split = "ood"
"""


def test_user_object_and_condition(tmp_path: Path) -> None:
    f = tmp_path / "user.toml"
    f.write_text(USER_TOML)
    env = AbaSimEnv("object-in-cup", "eraser", image_size=64, catalog=[f])
    obs, _ = env.reset(seed=0)
    eraser_id = next(i for i, n in env.labels.items() if n == "eraser")
    assert (obs["segmentation"]["front"] == eraser_id).sum() > 5
    img = obs["images"]["front"]
    assert img.shape == (64, 64, 3) and img.std() > 5
    demo = env.demonstrator()
    while not demo.finished:
        obs, *_ = env.step(demo.act())
    summary = env.episode_summary()
    env.close()
    assert summary["condition"] == "eraser" and summary["behaviour"] == "flat"
    assert summary["success"], summary
    assert np.all(np.isfinite(obs["proprio"]))
