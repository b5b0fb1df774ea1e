"""OOD detector: nearest-neighbour cosine score, conformal calibration, and the service over Zenoh."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.detector.detector import (
    CosineIndex,
    OODDetector,
    calibrate,
    conformal_lower_quantile,
    knn_similarity,
)

from ..support import EMBED_DIM as D
from ..support import id_embeddings, trajectories


@pytest.fixture(scope="module")
def id_data() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return id_embeddings()


def test_calibrated_threshold_keeps_false_alarms_near_alpha(id_data: tuple) -> None:
    z, ep, centre = id_data
    cal = calibrate(z, ep, alpha=0.05, seed=0)
    det = OODDetector(z[~np.isin(ep, cal.heldout_episodes)], cal)
    fresh, _ = trajectories(30, 40, seed=7, centre=centre)  # new ID episodes
    _s, ood, _n = det.score(fresh)
    assert ood.mean() <= 0.12, f"false-alarm rate {ood.mean():.3f} at alpha 0.05"
    far = np.random.default_rng(3).normal(0, 1, (200, D)).astype(np.float32)  # another region of the space
    assert det.score(far)[1].mean() > 0.9


def test_the_papers_min_score_would_flag_almost_everything(id_data: tuple) -> None:
    """The erratum: min over the bank is low for nearly every ID observation; max (NN) is not."""
    z, ep, _centre = id_data
    bank, held = z[ep >= 10], z[ep < 10]
    unit = bank / np.linalg.norm(bank, axis=1, keepdims=True)
    q = held / np.linalg.norm(held, axis=1, keepdims=True)
    min_scores, max_scores = (q @ unit.T).min(axis=1), knn_similarity(unit, held)[0]
    lam_min = np.quantile(min_scores, 0.05)
    assert np.median(max_scores) > 0.9 and np.median(min_scores) < np.median(max_scores) - 0.2
    assert lam_min < np.quantile(max_scores, 0.05)


def test_knn_and_quantile() -> None:
    bank = np.eye(4, dtype=np.float32)
    scores, nearest = knn_similarity(bank, np.array([[1, 0.1, 0, 0], [0, 0, 0, 2]], np.float32))
    assert list(nearest) == [0, 3] and scores[1] == pytest.approx(1.0)
    kth, _ = knn_similarity(bank, np.array([[1, 1, 0, 0]], np.float32), k=2)
    assert kth[0] == pytest.approx(1 / np.sqrt(2))
    assert conformal_lower_quantile(np.arange(19.0), 0.05) == 0.0
    assert conformal_lower_quantile(np.arange(10.0), 0.05) == float("-inf")


@pytest.mark.parametrize("k", [1, 3])
def test_pruned_index_matches_the_full_product_on_the_shipped_bank(k: int) -> None:
    """The two-stage search is exact: the same k-th score and nearest row as one full product,
    for ID queries (bank rows, slightly moved) and OOD ones (far off, where the bound prunes less)."""
    z = np.load(Path("checkpoints/object-in-cup/embedding_bank.npz"))["z"].astype(np.float32)
    index = CosineIndex(z)
    assert len(index) > 2048  # single queries take the pruned path
    rng = np.random.default_rng(k)
    rows = rng.integers(0, len(z), 60)
    scale = np.linspace(0.0, 2.0, 60)[:, None] * z.std(0)
    queries = z[rows] + scale * rng.standard_normal((60, z.shape[1])).astype(np.float32)
    want_s, want_n = knn_similarity(index.unit, queries, k)
    for q, ws, wn in zip(queries, want_s, want_n, strict=True):
        (got_s,), (got_n,) = index.search(q, k)
        assert got_s == pytest.approx(ws, abs=1e-5)
        # the same row, or another one just as similar (a tie up to rounding)
        assert got_n == wn or float(index.unit[got_n] @ (q / np.linalg.norm(q))) == pytest.approx(
            float(index.unit[wn] @ (q / np.linalg.norm(q))), abs=1e-5)
    batch_s, batch_n = index.search(queries, k)  # a batch: one product
    np.testing.assert_allclose(batch_s, want_s, atol=1e-6)
    assert np.array_equal(batch_n, want_n)


def test_pruned_search_with_fewer_rows_than_dims() -> None:
    """The rotation is completed to a full basis when the bank has fewer rows than dimensions."""
    rng = np.random.default_rng(0)
    bank = rng.normal(size=(10, 24)).astype(np.float32)
    index = CosineIndex(bank, head_dims=4)
    np.testing.assert_allclose(index.rotation.T @ index.rotation, np.eye(24), atol=1e-5)
    for q in rng.normal(size=(20, 24)).astype(np.float32):
        qu = q / np.linalg.norm(q)
        score, row = index.search_rotated(qu @ index.rotation, 2)
        want_s, want_n = knn_similarity(index.unit, q[None], 2)
        assert score == pytest.approx(want_s[0], abs=1e-5) and row == want_n[0]


def test_bad_embeddings_are_refused(id_data: tuple) -> None:
    z, ep, _ = id_data
    det = OODDetector(z, calibrate(z, ep))
    with pytest.raises(ValueError, match="dims"):
        det.score(np.zeros(D + 1, np.float32))
    with pytest.raises(ValueError, match="non-finite"):
        det.score(np.full(D, np.nan, np.float32))
    with pytest.raises(ValueError, match="non-empty"):
        CosineIndex(np.zeros((0, D), np.float32))


