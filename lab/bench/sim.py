"""Simulation benchmark: physics steps/s, control steps/s, renders/s and demonstrations/min.

``run_benchmark()`` measures, in this process (one core):

* ``physics_steps_per_s``: ``mj_step`` on the sweep-trash scene (robot holding the wiper, trash);
* ``control_steps_per_s``: full 10 Hz control steps (IK + 50 physics steps), no rendering;
* ``renders_per_s_rgb`` / ``renders_per_s_seg``: one 96×96 camera image (RGB / segmentation);
* ``demos_per_min_<task>``: scripted demonstrations with both cameras' RGB + segmentation
  rendered every step, as ``collect`` records them (one worker; ``collect`` runs several).
"""

from __future__ import annotations

import time
from typing import Any

import mujoco
import numpy as np

from aba_domain.catalog import default_catalog


def _timeit(fn: Any, min_time: float) -> float:
    """Calls of ``fn`` per second, repeating for at least ``min_time`` s."""
    n, start = 0, time.perf_counter()
    while True:
        fn()
        n += 1
        dt = time.perf_counter() - start
        if dt >= min_time:
            return n / dt


def run_benchmark(image_size: int = 96, demos: int = 3, min_time: float = 1.5, verbose: bool = True) -> dict[str, float]:
    """Measure the simulation's speed on this machine; prints a table when ``verbose``."""
    from services.sim.env import AbaSimEnv
    from services.sim.scripted import make_demonstrator

    cat = default_catalog()
    results: dict[str, float] = {}
    env = AbaSimEnv("sweep-trash", "mms", image_size=image_size, catalog=cat)
    env.reset(seed=0)
    m, d = env.sim.model, env.sim.data
    results["physics_steps_per_s"] = _timeit(lambda: mujoco.mj_step(m, d), min_time)
    env.reset(seed=0)
    demo = make_demonstrator(env.task, np.random.default_rng(0))
    results["control_steps_per_s"] = _timeit(lambda: env.sim.step(demo.act()), min_time)
    env.reset(seed=0)
    rig = env.rig
    results["renders_per_s_rgb"] = _timeit(lambda: rig.render_rgb(d, "front"), min_time)
    results["renders_per_s_seg"] = _timeit(lambda: rig.render_labels(d, "front"), min_time)
    env.close()
    for task, cond in (("sweep-trash", "paper"), ("object-in-cup", "pen")):
        env = AbaSimEnv(task, cond, image_size=image_size, catalog=cat)
        start = time.perf_counter()
        steps = 0
        for seed in range(demos):
            env.reset(seed=seed)
            dm = env.demonstrator()
            while not dm.finished and env.sim.step_count < env.max_steps:
                env.step(dm.act())
            steps += env.sim.step_count
        dt = time.perf_counter() - start
        env.close()
        results[f"demos_per_min_{task}"] = 60.0 * demos / dt
        results[f"steps_per_s_rendered_{task}"] = steps / dt
    if verbose:
        from rich.console import Console
        from rich.table import Table

        table = Table(title=f"simulation benchmark ({image_size}×{image_size}, one process)")
        table.add_column("measure")
        table.add_column("value", justify="right")
        for k, v in results.items():
            table.add_row(k, f"{v:,.1f}")
        Console().print(table)
    return results
