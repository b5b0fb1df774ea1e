"""What the benchmark asks: real OOD observations for the matcher, noisy bank rows for the detector.

Matcher queries are the scripted demonstrator's observations on each task's OOD condition
(``common.OOD_QUERY``: sweep-trash/doritos, object-in-cup/pencil), one every ``stride`` control
steps of ``seeds`` episodes, one per distinct proprioception, matched with the oracle's refined
correspondence text.

**Queries are distinct.** The matcher caches the mode labels of its last ``mode_cache`` (16)
candidate sets, so that a refinement at the same step reuses them. The benchmark cycles through
the observations; with fewer distinct ones per worker than the cache holds, a worker would answer
from that cache, and with 2 workers each seeing half of them the cache would make the pool scale
better than linearly. The defaults (10 seeds, stride 4: 100+ observations per task) keep every
worker's cycle longer than the cache; the report says so per task
(``queries.<task>.cache_hits_possible``, false).
"""

from __future__ import annotations

from typing import Any

import numpy as np


def ood_observations(task: str, condition: str, seeds: int = 3, stride: int = 8, max_per_seed: int | None = None,
                     catalog: Any = None) -> list[dict[str, Any]]:
    """Observations of the scripted demonstrator on an OOD condition: every ``stride`` steps of
    ``seeds`` episodes (seeds 1000, 1001, …), at most ``max_per_seed`` per episode; each with its
    images, segmentation, proprioception, seed and step."""
    from services.sim.env import AbaSimEnv

    env = AbaSimEnv(task, condition, catalog=catalog)
    out: list[dict[str, Any]] = []
    try:
        for seed in range(seeds):
            obs, _ = env.reset(seed=1000 + seed)
            demo = env.demonstrator()
            taken = 0
            while True:
                if obs["step"] % stride == 0:
                    out.append({"images": {c: v.copy() for c, v in obs["images"].items()},
                                "segmentation": {c: v.copy() for c, v in obs["segmentation"].items()},
                                "proprio": np.asarray(obs["proprio"], np.float32).copy(), "seed": 1000 + seed,
                                "step": int(obs["step"])})
                    taken += 1
                if demo.finished or env.sim.step_count >= env.max_steps or (max_per_seed and taken >= max_per_seed):
                    break
                obs, _r, term, trunc, _i = env.step(demo.act())
                if term or trunc:
                    break
    finally:
        env.close()
    return out


def distinct_by_proprio(observations: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The first observation of each distinct proprioception (every episode starts at the same
    pose), so that no two queries share a candidate set."""
    seen: set[bytes] = set()
    out = []
    for o in observations:
        key = np.asarray(o["proprio"], np.float32).tobytes()
        if key not in seen:
            seen.add(key)
            out.append(o)
    return out


def match_request(task: str, text: str, obs: dict[str, Any], backend: str, top_m: int, tag: str) -> Any:
    """The ``MatchRequest`` a controller sends for ``obs`` (segmentation only for the sim backend)."""
    from aba_proto import MatchRequest

    return MatchRequest(f"bench-{tag}", "bench", int(obs["step"]), task, text, proprio=obs["proprio"],
                        images=obs["images"], segmentation=obs["segmentation"] if backend == "sim" else None,
                        top_m=top_m, backend=backend, method="aba")


def detector_inputs(bank_z: np.ndarray, n: int, noise: float, seed: int = 0) -> np.ndarray:
    """``n`` embeddings (float32, (n, D)): random bank rows plus Gaussian noise of up to ``noise``
    × the per-dimension std, from exact ID rows to far off (OOD)."""
    rng = np.random.default_rng(seed)
    rows = rng.integers(0, len(bank_z), n)
    std = bank_z.std(0, keepdims=True)
    scale = rng.uniform(0.0, noise, (n, 1))
    return (bank_z[rows] + scale * std * rng.standard_normal((n, bank_z.shape[1]))).astype(np.float32)
