"""The baselines' retrieval score within O_q: cosine similarity (PolicyEmbed, DINOEmbed).

PolicyEmbed compares the policy embeddings z (D,); DINOEmbed compares frozen image features,
(D,) vectors or tokens (P, D) (``services.matcher.features``: a global token and pooled patch
tokens per camera), scored as the mean over tokens of the per-token cosine similarity.
"""

from __future__ import annotations

import numpy as np

from .errors import MatcherError


def cosine_scores(query: np.ndarray, feats: np.ndarray) -> np.ndarray:
    """Cosine similarity of ``query`` ((D,) or tokens (P, D)) with ``feats`` ((B, D) or (B, P, D)):
    for tokens, the mean over tokens of the per-token similarity. Returns (B,)."""
    q = np.asarray(query, dtype=np.float32)
    f = np.asarray(feats, dtype=np.float32)
    if f.ndim != q.ndim + 1 or f.shape[1:] != q.shape:
        raise MatcherError(f"feature shapes differ: query {q.shape}, candidates {f.shape}")
    qn = q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), 1e-12)
    fn = f / np.maximum(np.linalg.norm(f, axis=-1, keepdims=True), 1e-12)
    sims = (fn * qn[None]).sum(-1)
    return sims if sims.ndim == 1 else sims.mean(-1)


__all__ = ["cosine_scores"]
