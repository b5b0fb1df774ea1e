"""Helpers shared by unit and integration tests (plain functions; fixtures live in conftest.py)."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import pytest
import zenoh

from aba_proto import FeedbackRequest, Keys

#: embedding dimension of the detector's synthetic ID data
EMBED_DIM = 32
OOD_LABELS = {"sweep-trash": ["doritos", "crumpled napkin", "thumb tacks"],
              "object-in-cup": ["pencil", "battery", "jenga block"]}


def trajectories(n_episodes: int, steps: int, seed: int, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Smooth random walks around ``centre``: (n·steps, D) embeddings and their episode ids."""
    rng = np.random.default_rng(seed)
    z, ep = [], []
    for e in range(n_episodes):
        walk = centre + np.cumsum(rng.normal(0, 0.05, (steps, EMBED_DIM)), axis=0) + rng.normal(0, 0.3, EMBED_DIM)
        z.append(walk)
        ep += [e] * steps
    return np.concatenate(z).astype(np.float32), np.asarray(ep, np.int32)


def id_embeddings() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(z (N, D), episode (N,), centre (D,)) of 60 synthetic ID episodes."""
    centre = np.random.default_rng(42).normal(0, 1, EMBED_DIM)
    z, ep = trajectories(60, 40, seed=0, centre=centre)
    return z, ep, centre


def feedback_request(task: str, labels: list[str], step: int = 0, episode: str = "ep", error: str = "",
                     description: str = "") -> FeedbackRequest:
    return FeedbackRequest(f"r{step}", episode, step, task, reason="ood", labels=labels, error=error,
                           description=description, images={"front": np.zeros((8, 8, 3), np.uint8)})


def assert_positive_stats(s: dict) -> None:
    assert s["n"] > 0 and 0 < s["p50"] <= s["p99"] <= s["max"]


def until(what: str, cond: Callable[[], object], timeout: float) -> object:
    """Poll ``cond`` every 0.1 s until it is truthy (returns its value); fail the test after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = cond()
        if value:
            return value
        time.sleep(0.1)
    pytest.fail(f"not within {timeout:.0f} s: {what}")


def alive(session: zenoh.Session, keys: Keys, service: str) -> bool:
    """Whether some instance of ``service`` holds its liveliness token, as ``session`` sees it."""
    return any(r.ok is not None for r in session.liveliness().get(keys.alive_of(service), timeout=2))


def wait_alive(session: zenoh.Session, keys: Keys, service: str, timeout: float = 30.0) -> None:
    """Wait until ``session`` sees ``service`` live. A service declares its token after its queryables,
    so from then on a query from ``session`` has an answerer (a query sent the moment ``start()``
    returns may reach a client before the queryable's declaration has, and get no reply)."""
    until(f"{service} live under {keys.root}", lambda: alive(session, keys, service), timeout)


def process_gone(pid: int) -> bool:
    """Whether process ``pid`` has exited (no such process, or a zombie waiting to be reaped)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            return any(line.startswith("State:") and "Z" in line.split()[1] for line in f)
    except FileNotFoundError:
        return True
