"""OOD detection by nearest-neighbour cosine similarity against the ID embedding bank.

IDScore(ô) = the k-th largest cosine similarity between E(ô) and the bank's embeddings
(k = 1: the nearest neighbour). ERRATUM: the paper writes ``min`` over ID observations; the
minimum similarity to *any* ID observation is low for almost every observation (the bank spans
a whole task), which makes almost everything OOD. The intended score is the nearest-neighbour
(max) similarity, or a k-th-NN variant for robustness to single outliers.

The threshold λ is **calibrated**, not hand-picked: hold out whole ID episodes, score their
observations against the bank without them, and take the conformal lower quantile at the
requested false-alarm rate α — the ⌊α (n + 1)⌋-th smallest of the n held-out scores — so a new
ID observation is flagged OOD with probability ≤ α (for exchangeable data). The calibration is
stored next to the bank (``ood_calibration.json``).

Shapes: bank (N, D) float32; queries (B, D) or (D,). No Python loop over the bank: a batch is
one matrix product (:func:`knn_similarity`); a single control-step query goes through
:class:`CosineIndex`, an *exact* two-stage search (a bound prunes most of the bank, the rest is
scored in full) that reads a fraction of the bank's bytes.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from aba_domain.ood_calibration import Calibration


def _unit(z: np.ndarray) -> np.ndarray:
    z = np.asarray(z, dtype=np.float32)
    return z / np.maximum(np.linalg.norm(z, axis=-1, keepdims=True), 1e-12)


def knn_similarity(bank_unit: np.ndarray, queries: np.ndarray, k: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """k-th largest cosine similarity of each query against unit-norm ``bank_unit`` (N, D).

    Returns (scores (B,), index (B,) of the nearest neighbour).
    """
    q = _unit(np.atleast_2d(queries))
    sims = q @ bank_unit.T  # (B, N)
    nearest = np.argmax(sims, axis=1)
    if k == 1:
        return sims[np.arange(len(q)), nearest], nearest
    kth = np.partition(sims, -k, axis=1)[:, -k]
    return kth, nearest


class CosineIndex:
    """Exact k-th nearest-neighbour cosine similarity, fast for one query at a time.

    A matrix–vector product over the whole bank is bound by memory bandwidth (20 k × 138 float32
    = 11 MB per query for object-in-cup). The index rotates the unit bank into its principal
    axes (an orthonormal rotation R from the SVD: dot products are unchanged) and splits each
    rotated vector into a ``head`` (first ``d`` axes, which carry almost all the energy) and a
    tail. By Cauchy–Schwarz, for unit q and b:

        q·b = q_h·b_h + q_t·b_t  ≤  q_h·b_h + ‖q_t‖ ‖b_t‖   (the upper bound)

    Stage 1 computes the bound for every row from the (N, d) head alone. A lower bound ℓ on the
    k-th largest similarity comes from scoring the k rows with the largest head products
    exactly. Every row whose upper bound is below ℓ cannot be among the k nearest; stage 2
    scores the remaining rows exactly. The result equals :func:`knn_similarity` up to float
    rounding (a margin of ``eps`` keeps rounding from pruning a true neighbour).

    Shapes: bank (N, D); ``search`` queries (B, D) → scores (B,), nearest row (B,).
    """

    def __init__(self, bank_z: np.ndarray, head_dims: int = 16, eps: float = 1e-5) -> None:
        self.unit = np.ascontiguousarray(_unit(bank_z))
        if self.unit.ndim != 2 or len(self.unit) == 0:
            raise ValueError(f"the bank must be a non-empty (N, D) array, got shape {self.unit.shape}")
        dim = self.unit.shape[1]
        self.d = max(1, min(head_dims, dim))
        self.eps = eps
        _u, _s, vt = np.linalg.svd(self.unit, full_matrices=False)
        self.rotation = np.ascontiguousarray(vt.T.astype(np.float32))  # (D, r), r = min(N, D)
        if self.rotation.shape[1] < dim:  # fewer rows than dims: complete the basis (QR of the rest)
            q, _r = np.linalg.qr(np.concatenate([self.rotation, np.eye(dim, dtype=np.float32)], axis=1))
            self.rotation = np.ascontiguousarray(q[:, :dim].astype(np.float32))
        rotated = self.unit @ self.rotation
        self.rotated = np.ascontiguousarray(rotated)
        self.head = np.ascontiguousarray(rotated[:, : self.d])
        self.tail_norm = np.linalg.norm(rotated[:, self.d:], axis=1).astype(np.float32)

    def __len__(self) -> int:
        return len(self.unit)

    def search(self, queries: np.ndarray, k: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """k-th largest cosine similarity and nearest row of each query (as :func:`knn_similarity`)."""
        q = np.atleast_2d(np.asarray(queries, dtype=np.float32))
        if len(q) > 4 or len(self.unit) < 4 * k or len(self.unit) <= 2048:
            return knn_similarity(self.unit, q, k)  # a batch or a small bank: one matrix product is cheaper
        scores = np.empty(len(q), np.float32)
        nearest = np.empty(len(q), np.int64)
        for i, qi in enumerate(q):  # at most 4 queries; each is vectorised over the bank
            qr = qi @ self.rotation  # rotating first and normalising after: fewer passes per query
            scores[i], nearest[i] = self.search_rotated(qr / max(math.sqrt(float(qr @ qr)), 1e-12), k)
        return scores, nearest

    def search_rotated(self, qr: np.ndarray, k: int) -> tuple[float, int]:
        """The pruned two-stage search of one unit query already rotated into the principal axes
        (``q @ rotation``, (D,)) → (k-th largest similarity, nearest row)."""
        head = self.head @ qr[: self.d]  # (N,)
        tail = qr[self.d:]
        upper = head + math.sqrt(float(tail @ tail)) * self.tail_norm
        seed = np.argpartition(head, -k)[-k:] if k > 1 else np.array([int(np.argmax(head))])
        lower = float(np.min(self.rotated[seed] @ qr))  # ≤ the true k-th largest similarity
        rows = np.flatnonzero(upper >= lower - self.eps)  # ⊇ the k nearest rows (includes seed)
        if 4 * len(rows) > len(self.rotated):  # a query far from the bank's span: the bound prunes
            rows = np.arange(len(self.rotated))  # little, and gathering rows costs more than all of them
            sims = self.rotated @ qr
        else:
            sims = self.rotated[rows] @ qr
        best = int(np.argmax(sims))
        kth = sims[best] if k == 1 else np.partition(sims, -k)[-k]
        return float(kth), int(rows[best])


def conformal_lower_quantile(scores: np.ndarray, alpha: float) -> float:
    """The ⌊α (n + 1)⌋-th smallest score (−inf when n is too small for that α)."""
    s = np.sort(np.asarray(scores, dtype=np.float64))
    rank = math.floor(alpha * (len(s) + 1))
    return float(s[rank - 1]) if rank >= 1 else float("-inf")


def calibrate(z: np.ndarray, episode: np.ndarray, alpha: float = 0.05, k: int = 1, heldout_fraction: float = 0.2,
              seed: int = 0, model_sha256: str = "") -> Calibration:
    """Hold out a fraction of the ID episodes, score them against the rest, return λ at rate α."""
    if not 0 < alpha < 1:
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")
    episodes = np.unique(episode)
    if len(episodes) < 2:
        raise ValueError("calibration needs at least two episodes")
    rng = np.random.default_rng(seed)
    n_held = max(1, round(heldout_fraction * len(episodes)))
    held = np.sort(rng.choice(episodes, size=n_held, replace=False))
    mask = np.isin(episode, held)
    scores, _ = knn_similarity(_unit(z[~mask]), z[mask], k)
    return Calibration(threshold=conformal_lower_quantile(scores, alpha), alpha=alpha, k=k,
                       n_calibration=int(mask.sum()), heldout_episodes=[int(e) for e in held],
                       model_sha256=model_sha256)


class OODDetector:
    """Scores embeddings against a bank; ``is_ood`` when the score is below λ."""

    def __init__(self, bank_z: np.ndarray, calibration: Calibration) -> None:
        self.index = CosineIndex(bank_z)
        self.bank_unit = self.index.unit
        self.calibration = calibration

    @property
    def threshold(self) -> float:
        return self.calibration.threshold

    def score(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """z (B, D) or (D,) → (scores (B,), is_ood (B,) bool, nearest row (B,))."""
        z = np.atleast_2d(np.asarray(z, dtype=np.float32))
        if z.shape[1] != self.bank_unit.shape[1]:
            raise ValueError(f"embedding has {z.shape[1]} dims, the bank {self.bank_unit.shape[1]}")
        if not np.all(np.isfinite(z)):
            raise ValueError("embedding has non-finite values")
        scores, nearest = self.index.search(z, self.calibration.k)
        return scores, scores < self.threshold, nearest


def calibrate_bank(bank: Any, alpha: float = 0.05, k: int = 1) -> Calibration:
    """:func:`calibrate` on an embedding bank (:class:`aba_domain.embedding_bank.EmbeddingBank`), tagged with its
    checkpoint's sha256."""
    return calibrate(bank.z, bank.episode, alpha=alpha, k=k, model_sha256=str(bank.meta.get("model_sha256", "")))
