"""The closed control loop: episodes run through the real services (sim ↔ policy over Zenoh).

Per chunk the controller stacks the last ``obs_horizon`` observations (the first one repeated at
the start of an episode, as in training), asks the policy for a plan, sends the plan's executable
rows to the sim as an ActionChunk and waits for their observations, until the sim says the
episode is done. The controller is light: no model and no physics run in it.

``method`` selects the loop: ``vanilla`` is the policy with no intervention.
"""

from __future__ import annotations

import logging
import time
import uuid
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np
import zenoh

from aba_proto import ActionChunk, Keys, Observation

from .clients import PolicyClient, ServiceError, SimClient

log = logging.getLogger(__name__)
METHODS = ("vanilla",)


@dataclass
class EpisodeRecord:
    """One rollout's outcome (the ``episodes`` rows of ``aba rollout --json``)."""

    task: str
    condition: str
    method: str
    seed: int
    subgoals: dict[str, bool]
    subgoal_names: dict[str, str]
    success: bool
    steps: int
    feedback_requests: int = 0
    wall_s: float = 0.0
    policy_ms_p50: float = 0.0
    reason: str = ""

    def to_json(self) -> dict:
        return asdict(self)


@dataclass
class Summary:
    episodes: int
    success_rate: float
    subgoal_rates: dict[str, float] = field(default_factory=dict)
    mean_steps: float = 0.0
    mean_feedback_requests: float = 0.0


def summarise(records: list[EpisodeRecord]) -> Summary:
    if not records:
        return Summary(0, 0.0)
    names = sorted({k for r in records for k in r.subgoals})
    return Summary(
        episodes=len(records),
        success_rate=float(np.mean([r.success for r in records])),
        subgoal_rates={k: float(np.mean([r.subgoals.get(k, False) for r in records])) for k in names},
        mean_steps=float(np.mean([r.steps for r in records])),
        mean_feedback_requests=float(np.mean([r.feedback_requests for r in records])),
    )


def _stack(history: deque[Observation]) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """History of To observations → images {cam: (To, H, W, 3)}, proprio (To, 10)."""
    cams = history[-1].images.keys()
    return ({c: np.stack([o.images[c] for o in history]) for c in cams},
            np.stack([o.proprio for o in history]).astype(np.float32))


def run_episode(session: zenoh.Session, keys: Keys, task: str, condition: str, seed: int, method: str = "vanilla",
                obs_horizon: int = 2, on_obs: Callable[[Observation], None] | None = None,
                timeout: float = 60.0) -> EpisodeRecord:
    """Run one episode to its end; ``on_obs`` sees every observation (e.g. to record a video)."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose from {list(METHODS)}")
    sim = SimClient(session, keys, timeout=timeout)
    policy = PolicyClient(session, keys, task, timeout=timeout)
    episode_id = f"{task}-{condition}-{seed}-{uuid.uuid4().hex[:6]}"
    t0 = time.monotonic()
    latencies: list[float] = []
    obs: Observation | None = None
    try:
        obs = sim.reset(episode_id, task, condition, seed)
        if on_obs is not None:
            on_obs(obs)
        history: deque[Observation] = deque([obs] * obs_horizon, maxlen=obs_horizon)
        while not obs.done:
            images, proprio = _stack(history)
            t1 = time.perf_counter()
            plan = policy.act(images, proprio, seed=seed * 100_003 + obs.step)
            latencies.append((time.perf_counter() - t1) * 1e3)
            rows = plan.actions[0, plan.execute_start: plan.execute_start + plan.execute_len]
            got = sim.execute(ActionChunk(episode_id, obs.step, actions=rows, n_execute=len(rows), source=method))
            for o in got:
                history.append(o)
                if on_obs is not None:
                    on_obs(o)
            obs = got[-1]
        summary = sim.summary()
    except ServiceError as exc:  # the episode is recorded as failed, with the reason, and the run goes on
        log.error("episode %s (seed %d) failed: %s", episode_id, seed, exc)
        return EpisodeRecord(task=task, condition=condition, method=method, seed=seed, subgoals={}, subgoal_names={},
                             success=False, steps=obs.step if obs is not None else 0, wall_s=time.monotonic() - t0,
                             reason=f"error: {exc}")
    finally:
        sim.close()
    # the paper's letters, in the task's sub-goal order (sweep: A aligned, B swept; cup: A grasped, B mode, C in_mug)
    letters = {chr(ord("A") + i): bool(v) for i, v in enumerate(summary.subgoals.values())}
    names = {chr(ord("A") + i): k for i, k in enumerate(summary.subgoals)}
    return EpisodeRecord(task=task, condition=condition, method=method, seed=seed, subgoals=letters, subgoal_names=names,
                         success=summary.success, steps=summary.steps, wall_s=time.monotonic() - t0,
                         policy_ms_p50=float(np.median(latencies)) if latencies else 0.0, reason=summary.reason)
