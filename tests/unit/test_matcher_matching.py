"""Matcher steps on small synthetic data: proprio filter, IoU / edge features, ranking, modes,
baselines, and the Matcher's contract."""

from __future__ import annotations

import math

import numpy as np
import pytest

from aba_domain.mask_index import index_from_label_images
from aba_proto.language import Correspondence, Feature
from services.matcher.alignment import BandMasks, QueryMasks, alignment_scores, iou, region_mask
from services.matcher.baselines import cosine_scores
from services.matcher.errors import MatcherError, NoCandidatesError
from services.matcher.matching import Matcher, MatcherConfig
from services.matcher.modes import behaviour_modes, mode_entropy
from services.matcher.proprio import ProprioMetric, TrajectoryTable, proprio_filter
from services.matcher.segmentation import SegmentMap

TABLE = {0: "background", 1: "table", 2: "robot", 3: "wiper", 4: "mug", 10: "pen", 11: "marker", 12: "pencil"}
IDS = {v: k for k, v in TABLE.items()}
H = W = 16


def rect(x0: int, x1: int, y0: int, y1: int, shape: tuple[int, int] = (H, W)) -> np.ndarray:
    """Bool mask of x in [x0, x1), y in [y0, y1)."""
    m = np.zeros(shape, dtype=bool)
    m[y0:y1, x0:x1] = True
    return m


def proprio_at(x: float, y: float = 0.0, z: float = 0.1, grip: float = 0.04) -> np.ndarray:
    q = np.zeros(10, dtype=np.float32)
    q[:3] = (x, y, z)
    q[3:9] = (1, 0, 0, 0, -1, 0)
    q[9] = grip
    return q


# ----------------------------------------------------------------------------- proprio filter
def test_proprio_filter_one_per_trajectory_and_lambda() -> None:
    # 3 trajectories of 5 rows moving along x; rows deliberately interleaved (not contiguous)
    episode = np.array([0, 1, 2] * 5)
    step = np.repeat(np.arange(5), 3)
    offsets = np.array([0.0, 0.02, 0.30])  # trajectory 2 is far away
    proprio = np.stack([proprio_at(0.1 * s + offsets[e]) for e, s in zip(episode, step, strict=True)])
    table = TrajectoryTable(episode, step)
    c = proprio_filter(proprio, proprio_at(0.21), table, lambda_q=0.05)
    assert list(c.traj) == [0, 1]  # one per trajectory, trajectory 2 beyond λ_q
    assert list(c.steps) == [2, 2]  # nearest rows: x = 0.2 and 0.22
    assert np.allclose(c.dist, [0.01, 0.01], atol=1e-6)
    assert all(episode[c.rows] == c.traj) and all(step[c.rows] == c.steps)
    assert not c.relaxed
    # no threshold: every trajectory
    c = proprio_filter(proprio, proprio_at(0.21), table, lambda_q=None)
    assert list(c.traj) == [0, 1, 2] and c.steps[2] == 0
    # exclude
    c = proprio_filter(proprio, proprio_at(0.21), table, lambda_q=0.05, exclude=[0])
    assert list(c.traj) == [1]
    # empty → relax (flagged) or error
    far = proprio_at(5.0)
    c = proprio_filter(proprio, far, table, lambda_q=0.05)
    assert c.relaxed and len(c) == 3
    with pytest.raises(NoCandidatesError, match="λ_q"):
        proprio_filter(proprio, far, table, lambda_q=0.05, on_empty="error")
    with pytest.raises(MatcherError):
        proprio_filter(proprio, np.zeros(3), table, lambda_q=0.05)


def test_proprio_metric_weights() -> None:
    m = ProprioMetric(w_rot=0.05, w_grip=1.0)
    a, b = proprio_at(0.0), proprio_at(0.0)
    b[3:9] = (0, 1, 0, -1, 0, 0)  # 90° about z: 6D distance = 2
    b[9] = 0.0  # closed gripper: 0.04 m
    assert m.distance(a[None], b)[0] == pytest.approx(math.sqrt((0.05 * 2) ** 2 + 0.04 ** 2), rel=1e-5)


# ----------------------------------------------------------------------------- IoU and edges
def test_regions_and_iou_exact() -> None:
    a = rect(2, 6, 3, 5)  # 4 × 2 px
    b = rect(2, 9, 3, 5)  # 7 × 2 px, same left edge
    band = 2
    assert iou(a, b) == pytest.approx(8 / 14)
    assert iou(region_mask(a, "left", band), region_mask(b, "left", band)) == 1.0  # x ∈ {2, 3} both
    assert iou(region_mask(a, "right", band), region_mask(b, "right", band)) == 0.0  # {4,5} vs {7,8}
    assert region_mask(a, "right", band).sum() == 4
    # top / base on a tall and a short segment sharing the top row
    t = rect(5, 7, 2, 10)  # 2 × 8
    s = rect(5, 7, 2, 5)  # 2 × 3
    assert iou(region_mask(t, "top", band), region_mask(s, "top", band)) == 1.0  # y ∈ {2, 3}
    assert iou(region_mask(t, "base", band), region_mask(s, "base", band)) == 0.0  # {8,9} vs {3,4}
    # band 6: t → y ∈ {4..9} (12 px), s → y ∈ {2, 3, 4} (6 px): ∩ = row 4 (2 px), ∪ = 16 px
    assert iou(region_mask(t, "base", 6), region_mask(s, "base", 6)) == pytest.approx(2 / 16)
    # empty masks: IoU 0
    z = np.zeros((H, W), dtype=bool)
    assert iou(z, z) == 0.0 and iou(a, z) == 0.0 and not region_mask(z, "left", band).any()


def _index(masks_per_row: list[dict[str, np.ndarray]], cams: tuple[str, ...] = ("front", "wrist")):
    ids = np.zeros((len(masks_per_row), H, W), dtype=np.uint8)
    for i, row in enumerate(masks_per_row):
        for lb, m in row.items():
            ids[i][m] = IDS[lb]
    return index_from_label_images({c: ids.copy() for c in cams}, TABLE, labels=["robot", "mug", "pen", "marker"])


def test_packed_alignment_equals_reference() -> None:
    rng = np.random.default_rng(0)
    rows = []
    for _ in range(12):
        m = rng.random((H, W)) < 0.25
        rows.append({"pen": m & (rng.random((H, W)) < 0.8)})
    index = _index(rows, cams=("front",))
    bands = BandMasks((H, W), 3)
    for _ in range(5):
        q = rng.random((H, W)) < 0.3
        query = QueryMasks.from_segments({"front": SegmentMap({"pencil": q}, (H, W))})
        for kind in ("overlap", "left", "right", "top", "base"):
            corr = Correspondence((Feature("pencil", "pen", kind),))
            f, per = alignment_scores(index, np.arange(12), query, corr, bands)
            ref = [iou(region_mask(index.masks([r], "front", "pen")[0], kind, 3), region_mask(q, kind, 3))
                   for r in range(12)]
            assert np.allclose(f, ref) and np.allclose(per[:, 0], ref)


# ----------------------------------------------------------------------------- the Matcher
def _matcher(rows: list[dict[str, np.ndarray]], proprio: np.ndarray | None = None, **cfg) -> Matcher:
    n = len(rows)
    index = _index(rows)
    proprio = np.stack([proprio_at(0.0)] * n) if proprio is None else proprio
    config = MatcherConfig(**{"lambda_q": 0.05, "edge_band": 2 / W, **cfg})
    return Matcher(index, proprio, np.arange(n), np.zeros(n, dtype=int), task="object-in-cup",
                   label_table=TABLE, config=config)


def _images(n_cams: int = 2) -> dict[str, np.ndarray]:
    return {c: np.zeros((H, W, 3), np.uint8) for c in ("front", "wrist")[:n_cams]}


def _seg(masks: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    ids = np.ones((H, W), dtype=np.uint8)
    for lb, m in masks.items():
        ids[m] = IDS[lb]
    return {"front": ids, "wrist": ids.copy()}


def test_ranking_prefers_the_overlapping_object() -> None:
    # one row per trajectory: a pen at x 0..4, 5..9, 10..14; a marker in traj 3 at the query spot
    rows = [{"pen": rect(0, 4, 6, 8)}, {"pen": rect(5, 9, 6, 8)}, {"pen": rect(10, 14, 6, 8)},
            {"marker": rect(5, 9, 6, 8)}]
    m = _matcher(rows)
    seg = _seg({"pencil": rect(5, 9, 6, 8)})
    r = m.match(_images(), seg, proprio_at(0.0), "match pencil with pen", top_m=1)
    assert r.method == "aba" and list(r.traj_ids[:1]) == [1]
    assert r.scores[0] == pytest.approx(2.0)  # IoU 1 in both cameras
    assert r.scores[1] == 0.0 and len(r.traj_ids) == 4
    # the correspondence decides: "pencil plays the marker" retrieves the marker trajectory
    r = m.match(_images(), seg, proprio_at(0.0), "match pencil with marker", top_m=1)
    assert r.traj_ids[0] == 3
    # one camera only
    m1 = _matcher(rows, camera_weights={"front": 1.0})
    r = m1.match(_images(), seg, proprio_at(0.0), "overlap pencil with pen")
    assert r.traj_ids[0] == 1 and r.scores[0] == pytest.approx(1.0)


def test_edges_select_the_aligned_end() -> None:
    # a long OOD pencil x 2..13; ID pens of length 5: left-aligned (traj 0), right-aligned (traj 1)
    rows = [{"pen": rect(2, 7, 6, 8)}, {"pen": rect(9, 14, 6, 8)}, {"pen": rect(6, 11, 6, 8)}]
    m = _matcher(rows)
    seg = _seg({"pencil": rect(2, 14, 6, 8)})
    q = proprio_at(0.0)
    assert m.match(_images(), seg, q, "align left edge of pencil with pen").traj_ids[0] == 0
    assert m.match(_images(), seg, q, "align right edge of pencil with pen").traj_ids[0] == 1
    r = m.match(_images(), seg, q, "align left and right edges of pencil with pen")
    assert set(r.traj_ids[:2]) == {0, 1} and r.scores[2] == 0.0
    assert r.feature_scores is not None and r.feature_scores.shape == (3, 2)


def test_pass_ranks_by_proprio_distance_and_modes() -> None:
    n = 6
    rows = [{"pen": rect(0, 4, 6, 8)}] * n
    proprio = np.stack([proprio_at(0.001 * (n - i)) for i in range(n)])  # traj 5 nearest
    m = _matcher(rows, proprio=proprio)
    up = np.zeros((16, 10))
    up[:, 1] = np.linspace(0, 0.2, 16)
    down = -up
    plans = np.stack([up, down, up, down, up, down])  # in candidate (trajectory) order
    r = m.match(_images(), None, proprio_at(0.0), Correspondence.passing(), top_m=4, plans_fn=plans)
    assert list(r.traj_ids) == [5, 4, 3, 2, 1, 0] and np.all(r.scores == 0)
    assert r.entropy == pytest.approx(math.log(2))  # top 4: two up, two down
    r = m.match(_images(), None, proprio_at(0.0), "pass", top_m=1, plans_fn=plans)
    assert r.entropy == 0.0


def test_kmeans_modes_and_entropy() -> None:
    rng = np.random.default_rng(0)
    base = np.zeros((16, 10))
    base[:, 1] = np.linspace(0, 0.2, 16)
    plans = np.stack([base * (1 if i % 2 == 0 else -1) + rng.normal(0, 0.002, (16, 10)) for i in range(10)])
    labels = behaviour_modes(plans, n_clusters=2, seed=0)
    assert labels.dtype == np.int32 and labels[0] == 0
    assert np.all(labels[::2] == labels[0]) and np.all(labels[1::2] != labels[0])
    assert np.array_equal(labels, behaviour_modes(plans, n_clusters=2, seed=0))  # deterministic
    assert mode_entropy(labels[:4]) == pytest.approx(math.log(2))  # mixed 2 + 2
    assert mode_entropy(labels[::2]) == 0.0  # pure
    assert mode_entropy(np.array([0, 1, 2])) == pytest.approx(math.log(3))
    # fewer distinct plans than clusters
    assert np.all(behaviour_modes(np.stack([base] * 5), n_clusters=3) == 0)


def test_plans_callable_is_cached_per_candidate_set() -> None:
    rows = [{"pen": rect(0, 4, 6, 8)}] * 4
    m = _matcher(rows)
    calls = []

    def plans_fn(r: np.ndarray) -> np.ndarray:
        calls.append(r.copy())
        out = np.zeros((len(r), 16, 10))
        out[:, :, 0] = np.where(r % 2 == 0, 0.1, -0.1)[:, None]
        return out

    seg = _seg({"pencil": rect(0, 4, 6, 8)})
    r1 = m.match(_images(), seg, proprio_at(0.0), "match pencil with pen", top_m=2, plans_fn=plans_fn)
    r2 = m.match(_images(), seg, proprio_at(0.0), "match pencil with pen; align left edge", top_m=2,
                 plans_fn=plans_fn)
    assert len(calls) == 1 and np.array_equal(calls[0], np.arange(4))
    assert set(r1.mode_labels) == {0, 1} and np.array_equal(np.sort(r1.mode_labels), np.sort(r2.mode_labels))
    fields = r1.reply_fields()
    assert fields["traj_ids"].dtype == np.int32 and fields["top_m"] == 2 and "total" in fields["timings_ms"]


def test_baselines_within_o_q() -> None:
    n = 4
    rows = [{"pen": rect(0, 4, 6, 8)}] * n
    proprio = np.stack([proprio_at(0.0), proprio_at(0.0), proprio_at(0.0), proprio_at(1.0)])  # traj 3 filtered
    z = np.array([[1, 0, 0], [0.6, 0.8, 0], [0, 1, 0], [0, 1, 0.01]], dtype=np.float32)
    m = Matcher(_index(rows), proprio, np.arange(n), np.zeros(n, int), task="object-in-cup", label_table=TABLE,
                z=z, config=MatcherConfig(lambda_q=0.05))
    r = m.match_policy_embed(np.array([0.0, 1.0, 0.0]), proprio_at(0.0), top_m=1)
    assert r.method == "policy-embed" and list(r.traj_ids) == [2, 1, 0]  # 3 is outside λ_q
    assert r.scores[0] == pytest.approx(1.0) and r.scores[1] == pytest.approx(0.8)
    tokens = np.zeros((n, 3, 2), dtype=np.float32)  # class token + 2 patch tokens
    tokens[:, :, 0] = 1.0
    tokens[1, 1:] = (0.0, 1.0)
    q = tokens[1].copy()
    r = m.match_features(q, tokens, proprio_at(0.0))
    assert r.method == "dino-embed" and r.traj_ids[0] == 1 and r.scores[0] == pytest.approx(1.0)
    assert r.scores[1] == pytest.approx(1 / 3)  # class token alike, patches orthogonal
    assert cosine_scores(np.array([1.0, 0.0]), np.array([[2.0, 0.0], [0.0, 3.0]])).tolist() == [1.0, 0.0]
    with pytest.raises(MatcherError):
        Matcher(_index(rows), proprio, np.arange(n), np.zeros(n, int)).match_policy_embed(z[0], proprio_at(0.0))


def test_matcher_errors() -> None:
    rows = [{"pen": rect(0, 4, 6, 8)}] * 3
    m = _matcher(rows)
    seg = _seg({"pencil": rect(0, 4, 6, 8)})
    from aba_proto.language import LanguageError

    with pytest.raises(LanguageError, match="unknown ID label 'pencil'"):
        m.match(_images(), seg, proprio_at(0.0), "match pen with pencil")
    with pytest.raises(MatcherError, match="not on the ID side"):
        m.match(_images(), seg, proprio_at(0.0), Correspondence((Feature("pen", "pencil"),)))
    with pytest.raises(MatcherError, match="plans must be"):
        m.match(_images(), seg, proprio_at(0.0), "pass", plans_fn=np.zeros((2, 16, 10)))
    with pytest.raises(MatcherError, match="image front"):
        m.match({"front": np.zeros((8, 8, 3), np.uint8)}, None, proprio_at(0.0), "match pencil with pen",
                backend="cv")
    with pytest.raises(MatcherError, match="proprio"):
        m.match(_images(), seg, np.zeros(4), "pass")
