"""Step 1 of a match: the proprioceptive filter O_q.

The distance between proprioceptions q = (p, r6, g) (``aba_proto.spaces``: TCP position m, rot6d,
gripper width m) is

    d(q, q̂) = sqrt(‖p − p̂‖² + (w_rot · ‖r6 − r̂6‖)² + (w_grip · (g − ĝ))²)   [metres]

(defaults w_rot = 0.05 m per unit of 6D distance — a 90° turn ≈ 2 units ≈ 0.1 m —, w_grip = 1).
For every ID trajectory the row nearest to q̂ is taken; it is kept if d ≤ λ_q. That gives O_q, one
candidate per trajectory. **Empty O_q**: with ``on_empty="relax"`` (default) the λ_q test is
dropped and every trajectory's nearest row is kept (``relaxed=True``; the caller may ask the
expert or act nominally); ``on_empty="error"`` raises :class:`NoCandidatesError`.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from aba_proto.spaces import PROPRIO_FIELDS

from .errors import MatcherError, NoCandidatesError


@dataclass(frozen=True)
class ProprioMetric:
    """d(q, q̂) — see the module docstring. ``w_rot`` in metres per 6D unit; ``w_grip`` unitless."""

    w_rot: float = 0.05
    w_grip: float = 1.0

    def distance(self, q: np.ndarray, q_hat: np.ndarray) -> np.ndarray:
        """(N, 10), (10,) → (N,) metres."""
        q = np.asarray(q, dtype=np.float32)
        d = q - np.asarray(q_hat, dtype=np.float32)[None, :]
        p, r, g = PROPRIO_FIELDS["pos"], PROPRIO_FIELDS["rot6d"], PROPRIO_FIELDS["gripper_width"]
        return np.sqrt((d[:, p] ** 2).sum(1) + (self.w_rot ** 2) * (d[:, r] ** 2).sum(1)
                       + (self.w_grip ** 2) * (d[:, g] ** 2).sum(1))


@dataclass(frozen=True)
class Candidates:
    """O_q: one row per kept trajectory (ascending trajectory id)."""

    rows: np.ndarray  # (B,) dataset rows
    traj: np.ndarray  # (B,) trajectory ids
    steps: np.ndarray  # (B,) step within the trajectory
    dist: np.ndarray  # (B,) d(q, q̂), metres
    relaxed: bool = False  # True: nothing was within λ_q, every trajectory's nearest row is kept

    def __len__(self) -> int:
        return int(self.rows.shape[0])


class TrajectoryTable:
    """Row layout of the ID dataset: per-trajectory row lists padded into a matrix, for a
    vectorised per-trajectory argmin."""

    def __init__(self, episode: np.ndarray, step: np.ndarray) -> None:
        self.episode = np.asarray(episode, dtype=np.int64)
        self.step = np.asarray(step, dtype=np.int64)
        n = len(self.episode)
        self.traj_ids, counts = np.unique(self.episode, return_counts=True)
        order = np.lexsort((self.step, self.episode))
        lmax = int(counts.max()) if len(counts) else 0
        self.pad = np.full((len(self.traj_ids), lmax), n, dtype=np.int64)  # n = sentinel row
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        pos = np.arange(n) - np.repeat(starts, counts)
        self.pad[np.repeat(np.arange(len(self.traj_ids)), counts), pos] = order

    def nearest(self, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per trajectory: (row of the smallest ``dist``, that distance)."""
        d = np.append(np.asarray(dist, dtype=np.float64), np.inf)[self.pad]
        j = d.argmin(1)
        k = np.arange(len(self.traj_ids))
        return self.pad[k, j], d[k, j]


def proprio_filter(proprio: np.ndarray, q_hat: np.ndarray, table: TrajectoryTable, lambda_q: float | None,
                   metric: ProprioMetric = ProprioMetric(), on_empty: str = "relax",
                   exclude: Iterable[int] | None = None) -> Candidates:
    """O_q (see module docstring). ``exclude``: trajectory ids to leave out (leave-one-out tests)."""
    q_hat = np.asarray(q_hat, dtype=np.float32).reshape(-1)
    if q_hat.shape != (proprio.shape[1],) or not np.all(np.isfinite(q_hat)):
        raise MatcherError(f"proprio must be a finite ({proprio.shape[1]},) vector, got shape {q_hat.shape}")
    rows, d = table.nearest(metric.distance(proprio, q_hat))
    keep = np.isfinite(d)
    if exclude is not None:
        keep &= ~np.isin(table.traj_ids, np.asarray(list(exclude)))
    within = keep & (d <= (np.inf if lambda_q is None else lambda_q))
    relaxed = False
    if not within.any():
        if on_empty == "error" or not keep.any():
            raise NoCandidatesError(f"no ID trajectory within λ_q = {lambda_q} m of the current proprioception "
                                    f"(nearest: {np.min(d[keep]) if keep.any() else float('nan'):.3f} m)")
        within, relaxed = keep, True
    r = rows[within]
    return Candidates(r, table.traj_ids[within], table.step[r], d[within].astype(np.float32), relaxed)


__all__ = ["Candidates", "ProprioMetric", "TrajectoryTable", "proprio_filter"]
