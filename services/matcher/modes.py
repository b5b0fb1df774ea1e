"""Step 3 of a match: the candidates' behaviour modes and their entropy.

The action plans of all candidates ``(B, T, 10)`` (from the policy's batch API, passed in) are
flattened to [positions (T·3), w_rot · rot6d (T·6)] and clustered by K-means (scikit-learn,
``n_c`` clusters, fixed seed, 3 restarts, one thread, n_c ≤ the number of distinct plans); the
labels are numbered by first appearance. The entropy (nats) of the labels among the top-M is
H = −Σ_k p_k ln p_k.
"""

from __future__ import annotations

import warnings

import numpy as np

from aba_proto.spaces import PROPRIO_FIELDS

from .errors import MatcherError


def plan_features(plans: np.ndarray, w_rot: float = 0.05) -> np.ndarray:
    """(B, T, 10) → (B, T·9): positions and w_rot-scaled rot6d, flattened."""
    plans = np.asarray(plans, dtype=np.float64)
    if plans.ndim != 3 or plans.shape[2] < 9:
        raise MatcherError(f"plans must be (B, T, 10), got {plans.shape}")
    pos = plans[:, :, PROPRIO_FIELDS["pos"]]
    rot = plans[:, :, PROPRIO_FIELDS["rot6d"]] * w_rot
    return np.concatenate([pos, rot], axis=2).reshape(len(plans), -1)


def behaviour_modes(plans: np.ndarray, n_clusters: int = 2, seed: int = 0, w_rot: float = 0.05) -> np.ndarray:
    """(B,) int32 K-means mode label per plan (scikit-learn, fixed seed; see module docstring)."""
    from sklearn.cluster import KMeans
    from threadpoolctl import threadpool_limits

    x = plan_features(plans, w_rot)
    b = len(x)
    if b == 0:
        return np.zeros(0, dtype=np.int32)
    n_distinct = len(np.unique(np.round(x, 6), axis=0))
    k = max(1, min(int(n_clusters), n_distinct))
    if k == 1:
        return np.zeros(b, dtype=np.int32)
    # one thread: a worker is one single-threaded process, and OpenMP threads would compete with the
    # other workers for the same cores
    with warnings.catch_warnings(), threadpool_limits(1):
        warnings.simplefilter("ignore")
        km = KMeans(n_clusters=k, n_init=3, random_state=seed, max_iter=100).fit(x)
    # relabel by first appearance, so labels do not depend on K-means' internal numbering
    _, first = np.unique(km.labels_, return_index=True)
    remap = np.empty(k, dtype=np.int32)
    remap[km.labels_[np.sort(first)]] = np.arange(len(first), dtype=np.int32)
    return remap[km.labels_]


def mode_entropy(labels: np.ndarray) -> float:
    """Entropy (nats) of the label distribution; 0 for an empty set."""
    labels = np.asarray(labels)
    if labels.size == 0:
        return 0.0
    _, counts = np.unique(labels, return_counts=True)
    p = counts / counts.sum()
    return float(max(0.0, -(p * np.log(p)).sum()))


__all__ = ["behaviour_modes", "mode_entropy", "plan_features"]
