"""The matcher's steps for one OOD query, vectorised over the candidate axis (paper Sec. 4.2–4.4).

1. **Proprioceptive filter** (:func:`proprio_filter`). The distance between proprioceptions
   q = (p, r6, g) (``aba_proto.spaces``: TCP position m, rot6d, gripper width m) is

       d(q, q̂) = sqrt(‖p − p̂‖² + (w_rot · ‖r6 − r̂6‖)² + (w_grip · (g − ĝ))²)   [metres]

   (defaults w_rot = 0.05 m per unit of 6D distance — a 90° turn ≈ 2 units ≈ 0.1 m —, w_grip = 1).
   For every ID trajectory the row nearest to q̂ is taken; it is kept if d ≤ λ_q. That gives O_q, one
   candidate per trajectory. **Empty O_q**: with ``on_empty="relax"`` (default) the λ_q test is
   dropped and every trajectory's nearest row is kept (``relaxed=True`` in the result, the caller
   may ask the expert or act nominally); ``on_empty="error"`` raises :class:`NoCandidatesError`.

2. **Functional alignment** (:func:`alignment_scores`). For a feature (X, Y, kind) the OOD mask
   ω̂ of label X and each candidate's ID mask ω of label Y are reduced to a region R_kind and
   compared by IoU(R(ω), R(ω̂)) = |∩| / |∪| (0 when both are empty). With the segment's pixel
   extent x_min…x_max, y_min…y_max (image axes, y down) and the band width b pixels
   (``edge_band`` · image width, default 1/16 → 6 px at 96 px):

   ====== =====================================================
   kind   region of the segment ω
   ====== =====================================================
   overlap ω itself
   left    {(x, y) ∈ ω : x < x_min + b}
   right   {(x, y) ∈ ω : x > x_max − b}
   top     {(x, y) ∈ ω : y < y_min + b}
   base    {(x, y) ∈ ω : y > y_max − b}
   ====== =====================================================

   f = Σ_features Σ_cameras w_cam · IoU, summed over both cameras by default (``camera_weights``;
   a weight 0 drops a camera). All candidates are scored at once on packed bits (bitwise AND +
   popcount over the ``(B, H·W/8)`` candidate axis); the regions are cut with precomputed
   column/row band masks, no unpacking.

   Ranking: by f, descending; ties (e.g. "pass", which has no features, or all-zero f) by the
   proprioceptive distance, ascending. The first ``top_m`` are O_f.

3. **Behaviour modes** (:func:`behaviour_modes`, :func:`mode_entropy`). The action plans of all
   candidates ``(B, T, 10)`` (from the policy's batch API, passed in) are flattened to
   [positions (T·3), w_rot · rot6d (T·6)] and clustered by K-means (scikit-learn, ``n_c``
   clusters, fixed seed, 3 restarts, one thread, n_c ≤ number of distinct plans); the entropy (nats) of the labels among
   the top-M is H = −Σ_k p_k ln p_k.

4. **Baselines** within O_q: PolicyEmbed — cosine similarity of the policy embeddings z
   (:func:`cosine_scores`); DINOEmbed — the same on given feature vectors ((D,) or tokens (P, D):
   the mean over tokens of the per-token cosine similarity, e.g. class token + patch tokens).

:class:`Matcher` holds the indexed ID side of a task (mask index + proprio/episode/step arrays +
optional embeddings) and answers ``match(...)`` with a :class:`MatchResult`; transport-free.
"""

from __future__ import annotations

import logging
import time
import warnings
from collections import OrderedDict
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from aba.domain.catalog import FIXTURES
from aba.domain.mask_index import MaskIndex
from aba_proto.language import KINDS, Correspondence, Feature, LanguageError, parse
from aba_proto.spaces import PROPRIO_FIELDS

from .segmentation import Segmenter, SegmentMap, make_segmenter

log = logging.getLogger(__name__)

PlansArg = np.ndarray | Callable[[np.ndarray], np.ndarray] | None


class MatcherError(ValueError):
    """A query the matcher cannot answer (bad shapes, unknown labels, ...)."""


class NoCandidatesError(MatcherError):
    """No ID trajectory has a row within λ_q of the current proprioception."""


# ----------------------------------------------------------------------------- 1. proprio filter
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


# ----------------------------------------------------------------------------- 2. alignment
_POP = np.array([bin(i).count("1") for i in range(256)], dtype=np.uint8)


def popcount(bits: np.ndarray) -> np.ndarray:
    """Set bits along the last axis of a uint8 array."""
    if hasattr(np, "bitwise_count"):
        return np.bitwise_count(bits).sum(-1, dtype=np.int64)
    return _POP[bits].sum(-1, dtype=np.int64)


class BandMasks:
    """Packed masks of pixel bands, one per start coordinate: ``left[x0]`` = {x < x0 + b},
    ``right[x1]`` = {x > x1 − b}, ``top[y0]`` = {y < y0 + b}, ``base[y1]`` = {y > y1 − b}; index
    ``W`` / ``H`` (for an empty segment, bbox −1) is the empty band."""

    def __init__(self, shape: tuple[int, int], band: int) -> None:
        h, w = shape
        self.shape, self.band = (h, w), int(band)
        ys, xs = np.mgrid[0:h, 0:w]
        b = self.band

        def pack(m: np.ndarray) -> np.ndarray:
            return np.packbits(m.reshape(m.shape[0], -1), axis=1)

        cx = np.arange(w)[:, None, None]
        cy = np.arange(h)[:, None, None]
        empty = np.zeros((1, h, w), dtype=bool)
        self.left = pack(np.concatenate([xs[None] < cx + b, empty]))
        self.right = pack(np.concatenate([xs[None] > cx - b, empty]))
        self.top = pack(np.concatenate([ys[None] < cy + b, empty]))
        self.base = pack(np.concatenate([ys[None] > cy - b, empty]))

    def region(self, bits: np.ndarray, bbox: np.ndarray, kind: str) -> np.ndarray:
        """Packed region ``kind`` of packed masks ``bits`` (B, nbytes) with bboxes (B, 4)."""
        if kind == "overlap":
            return bits
        h, w = self.shape
        bbox = np.asarray(bbox)
        empty = bbox[:, 0] < 0
        if kind == "left":
            idx, table, n = bbox[:, 0], self.left, w
        elif kind == "right":
            idx, table, n = bbox[:, 2], self.right, w
        elif kind == "top":
            idx, table, n = bbox[:, 1], self.top, h
        elif kind == "base":
            idx, table, n = bbox[:, 3], self.base, h
        else:
            raise MatcherError(f"unknown feature kind {kind!r}; valid: {', '.join(KINDS)}")
        return bits & table[np.where(empty, n, idx).astype(np.int64)]


def iou_packed(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of packed masks along the last axis (broadcasting); 0 where both are empty."""
    inter = popcount(a & b)
    union = popcount(a | b)
    return np.where(union > 0, inter / np.maximum(union, 1), 0.0)


def region_mask(mask: np.ndarray, kind: str, band: int) -> np.ndarray:
    """Unpacked reference of a region (module docstring table): (H, W) bool → (H, W) bool."""
    m = np.asarray(mask, dtype=bool)
    if kind == "overlap" or not m.any():
        return m.copy()
    ys, xs = np.nonzero(m)
    yy, xx = np.mgrid[0:m.shape[0], 0:m.shape[1]]
    sel = {"left": xx < xs.min() + band, "right": xx > xs.max() - band,
           "top": yy < ys.min() + band, "base": yy > ys.max() - band}[kind]
    return m & sel


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two bool masks (0 when both are empty)."""
    a, b = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    u = int((a | b).sum())
    return int((a & b).sum()) / u if u else 0.0


@dataclass(frozen=True)
class QueryMasks:
    """The OOD side of one query, packed like the index: per camera, label → (bits, bbox)."""

    bits: dict[str, dict[str, np.ndarray]]
    bbox: dict[str, dict[str, np.ndarray]]

    @classmethod
    def from_segments(cls, segments: Mapping[str, SegmentMap]) -> QueryMasks:
        from aba.domain.mask_index import bbox_of

        bits: dict[str, dict[str, np.ndarray]] = {}
        boxes: dict[str, dict[str, np.ndarray]] = {}
        for cam, sm in segments.items():
            bits[cam], boxes[cam] = {}, {}
            for lb, m in sm.masks.items():
                m = np.asarray(m, dtype=bool)
                bits[cam][lb] = np.packbits(m.reshape(-1))
                boxes[cam][lb] = bbox_of(m)
        return cls(bits, boxes)

    def get(self, cam: str, label: str, nbytes: int) -> tuple[np.ndarray, np.ndarray]:
        b = self.bits.get(cam, {}).get(label)
        if b is None:
            return np.zeros(nbytes, dtype=np.uint8), np.full(4, -1, dtype=np.int16)
        return b, self.bbox[cam][label]


def alignment_scores(index: MaskIndex, rows: np.ndarray, query: QueryMasks, correspondence: Correspondence,
                     bands: BandMasks, camera_weights: Mapping[str, float] | None = None,
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(f (B,), per-feature IoU summed over cameras (B, J)) for candidate ``rows``."""
    rows = np.asarray(rows, dtype=np.int64)
    feats = correspondence.features
    per = np.zeros((len(rows), len(feats)), dtype=np.float64)
    weights = {c: 1.0 for c in index.cameras} if camera_weights is None else dict(camera_weights)
    for j, feat in enumerate(feats):
        li = index.label_index(feat.id_label)
        for ci, cam in enumerate(index.cameras):
            wc = float(weights.get(cam, 0.0))
            if wc == 0.0:
                continue
            id_bits = index.bits[cam][rows, li]
            id_box = index.bbox[rows, ci, li]
            q_bits, q_box = query.get(cam, feat.ood_label, index.nbytes_per_mask)
            a = bands.region(id_bits, id_box, feat.kind)
            b = bands.region(q_bits[None, :], q_box[None, :], feat.kind)
            per[:, j] += wc * iou_packed(a, b)
    return per.sum(1), per


def rank(scores: np.ndarray, tiebreak: np.ndarray) -> np.ndarray:
    """Order: scores descending, then ``tiebreak`` ascending (stable)."""
    return np.lexsort((np.asarray(tiebreak), -np.round(np.asarray(scores, dtype=np.float64), 9)))


# ----------------------------------------------------------------------------- 3. behaviour modes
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
    # one thread: on a busy 2-core machine OpenMP threads made a 200-plan fit ~30× slower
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


# ----------------------------------------------------------------------------- 4. baselines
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


# ----------------------------------------------------------------------------- the matcher
@dataclass
class MatchResult:
    """Ranked candidates (best first) for one query; the first ``top_m`` are O_f."""

    method: str
    traj_ids: np.ndarray  # (K,) int32
    steps: np.ndarray  # (K,) int32
    rows: np.ndarray  # (K,) int64 dataset rows
    scores: np.ndarray  # (K,) float32: f (aba) or cosine similarity (baselines)
    mode_labels: np.ndarray  # (K,) int32, -1 when no plans were given
    proprio_dist: np.ndarray  # (K,) float32, metres
    top_m: int
    entropy: float  # nats, of the top-M mode labels (nan when no plans were given)
    timings_ms: dict[str, float] = field(default_factory=dict)
    relaxed: bool = False
    feature_scores: np.ndarray | None = None  # (K, J) per-feature IoU summed over cameras (aba)
    correspondence: Correspondence | None = None

    @property
    def top_rows(self) -> np.ndarray:
        return self.rows[: self.top_m]

    def reply_fields(self) -> dict[str, Any]:
        """Fields of ``aba_proto.MatchReply`` (besides request_id / worker_id)."""
        return {"traj_ids": self.traj_ids.astype(np.int32), "steps": self.steps.astype(np.int32),
                "scores": self.scores.astype(np.float32), "mode_labels": self.mode_labels.astype(np.int32),
                "proprio_dist": self.proprio_dist.astype(np.float32), "top_m": int(self.top_m),
                "entropy": float(self.entropy), "relaxed": bool(self.relaxed), "timings_ms": dict(self.timings_ms)}


@dataclass(frozen=True)
class MatcherConfig:
    lambda_q: float | None = 0.10  # m; None = no threshold
    metric: ProprioMetric = ProprioMetric()
    on_empty: str = "relax"  # or "error"
    edge_band: float = 1.0 / 16.0  # band width b as a fraction of the image width
    camera_weights: Mapping[str, float] | None = None  # None: every indexed camera, weight 1
    n_clusters: int = 2
    kmeans_seed: int = 0
    plan_w_rot: float = 0.05
    mode_cache: int = 16  # cached mode labelings (keyed by the candidate rows)


class Matcher:
    """The indexed ID side of one task, answering OOD queries; see the module docstring.

    ``index``: packed ID masks (rows in dataset order). ``proprio`` (N, 10), ``episode`` (N,),
    ``step`` (N,): the same rows' proprioception and trajectory layout (from the replay buffer or
    the embedding bank). ``z`` (N, D): policy embeddings (for PolicyEmbed). ``label_table``: the
    simulator's label ids (for the ``sim`` backend); ``task`` (for ``cv``).
    """

    def __init__(self, index: MaskIndex, proprio: np.ndarray, episode: np.ndarray, step: np.ndarray, *,
                 task: str | None = None, label_table: Mapping[int, str] | None = None,
                 z: np.ndarray | None = None, config: MatcherConfig | None = None,
                 segmenters: Mapping[str, Segmenter] | None = None) -> None:
        n = len(index)
        for name, arr in (("proprio", proprio), ("episode", episode), ("step", step), ("z", z)):
            if arr is not None and len(arr) != n:
                raise MatcherError(f"{name} has {len(arr)} rows, the mask index {n}")
        self.index = index
        self.proprio = np.asarray(proprio, dtype=np.float32)
        self.table = TrajectoryTable(episode, step)
        self.z = None if z is None else np.asarray(z, dtype=np.float32)
        self.config = config or MatcherConfig()
        self.task = task or index.meta.get("task")
        self.label_table = dict(label_table) if label_table is not None else None
        self.bands = BandMasks(index.shape, max(1, round(self.config.edge_band * index.shape[1])))
        self._segmenters: dict[str, Segmenter] = dict(segmenters or {})
        self._modes: OrderedDict[tuple, tuple[Any, np.ndarray]] = OrderedDict()

    # -- construction helpers
    @classmethod
    def from_dataset(cls, dataset: str, *, bank: Any = None, index: MaskIndex | None = None,
                     cache: str | None = None, config: MatcherConfig | None = None) -> Matcher:
        """Index a replay buffer (or load ``cache``); proprio/episode/step from the bank when
        given (its rows must be the dataset's), else from the buffer."""
        from aba.domain.replay_buffer import ReplayBuffer

        from .index import load_or_build_index

        buf = ReplayBuffer.open(dataset)
        index = index or load_or_build_index(dataset, cache)
        if bank is not None:
            proprio, episode, step, z = bank.proprio, bank.episode, bank.step, bank.z
        else:
            proprio = np.asarray(buf.data["state"][:])
            episode = np.searchsorted(buf.episode_ends, np.arange(buf.n_steps), side="right")
            starts = np.concatenate([[0], buf.episode_ends[:-1]])
            step = np.arange(buf.n_steps) - starts[episode]
            z = None
        return cls(index, proprio, episode, step, task=str(buf.attrs["task"]), label_table=buf.labels, z=z,
                   config=config)

    @property
    def id_labels(self) -> list[str]:
        return list(self.index.labels)

    @property
    def ood_labels(self) -> list[str]:
        if self.label_table is not None:
            return [v for v in self.label_table.values() if v not in ("background", "table")]
        return list(self.index.labels)

    def parse(self, text: str) -> Correspondence:
        """The expert's text against this task's vocabularies (raises ``LanguageError``)."""
        return parse(text, self.ood_labels, self.id_labels)

    def segmenter(self, backend: str) -> Segmenter:
        if backend not in self._segmenters:
            self._segmenters[backend] = make_segmenter(backend, task=self.task, label_table=self.label_table)
        return self._segmenters[backend]

    def candidates(self, proprio: np.ndarray, exclude: Iterable[int] | None = None,
                   lambda_q: float | str | None = "config") -> Candidates:
        lq = self.config.lambda_q if lambda_q == "config" else lambda_q
        return proprio_filter(self.proprio, proprio, self.table, lq, self.config.metric, self.config.on_empty,
                              exclude)

    # -- steps
    def segment_query(self, images: Mapping[str, np.ndarray], segmentation: Mapping[str, np.ndarray] | None,
                      labels: Sequence[str], backend: str = "auto") -> dict[str, SegmentMap]:
        if backend == "auto":
            backend = "sim" if segmentation else "cv"
        seg = self.segmenter(backend)
        out = {}
        for cam in self.index.cameras:
            if cam not in images:
                continue
            img = np.asarray(images[cam])
            if img.shape[:2] != self.index.shape:
                raise MatcherError(f"image {cam} is {img.shape[:2]}, the index {self.index.shape}")
            s = None if not segmentation else segmentation.get(cam)
            out[cam] = seg.segment(img, s, labels)
        if not out:
            raise MatcherError(f"no image for the indexed cameras {self.index.cameras}")
        return out

    def modes(self, cands: Candidates, plans: PlansArg) -> np.ndarray:
        """Mode labels of the candidates' plans; -1 without plans. With a callable, the labels are
        cached per (callable, candidate rows): the plans of ID rows do not depend on the query, so
        a refinement at the same step reuses them (``clear_cache()`` forgets them)."""
        if plans is None:
            return np.full(len(cands), -1, dtype=np.int32)
        key = tuple(cands.rows.tolist())
        if callable(plans):
            hit = self._modes.get(key)
            if hit is not None and hit[0] == plans:  # == : a bound method is a new object per access
                self._modes.move_to_end(key)
                return hit[1]
        a = np.asarray(plans(cands.rows) if callable(plans) else plans)
        if a.ndim != 3 or a.shape[0] != len(cands):
            raise MatcherError(f"plans must be ({len(cands)}, T, 10) for the candidates, got {a.shape}")
        labels = behaviour_modes(a, self.config.n_clusters, self.config.kmeans_seed, self.config.plan_w_rot)
        if callable(plans):
            self._modes[key] = (plans, labels)
            while len(self._modes) > self.config.mode_cache:
                self._modes.popitem(last=False)
        return labels

    def clear_cache(self) -> None:
        self._modes.clear()

    def _resolve(self, correspondence: Correspondence | str) -> Correspondence:
        c = self.parse(correspondence) if isinstance(correspondence, str) else correspondence
        if not isinstance(c, Correspondence):
            raise MatcherError(f"correspondence must be text or a Correspondence, got {type(c).__name__}")
        missing = [f.id_label for f in c.features if f.id_label not in self.index.labels]
        if missing:
            raise MatcherError(f"ID label(s) {sorted(set(missing))} are not on the ID side; "
                               f"ID labels: {', '.join(self.index.labels)}")
        return c

    def _finish(self, method: str, cands: Candidates, scores: np.ndarray, top_m: int, plans: PlansArg,
                timings: dict[str, float], t0: float, per: np.ndarray | None = None,
                corr: Correspondence | None = None) -> MatchResult:
        t = time.perf_counter()
        order = rank(scores, cands.dist)
        timings["rank"] = (time.perf_counter() - t) * 1e3
        t = time.perf_counter()
        labels = self.modes(cands, plans)[order]
        m = max(1, min(int(top_m), len(order)))
        entropy = mode_entropy(labels[:m]) if plans is not None else float("nan")
        timings["modes"] = (time.perf_counter() - t) * 1e3
        timings["total"] = (time.perf_counter() - t0) * 1e3
        return MatchResult(method, cands.traj[order].astype(np.int32), cands.steps[order].astype(np.int32),
                           cands.rows[order], np.asarray(scores, dtype=np.float32)[order], labels,
                           cands.dist[order], m, entropy, timings, cands.relaxed,
                           None if per is None else per[order].astype(np.float32), corr)

    # -- the queries
    def match(self, images: Mapping[str, np.ndarray], segmentation: Mapping[str, np.ndarray] | None,
              proprio: np.ndarray, correspondence: Correspondence | str, top_m: int = 5,
              plans_fn: PlansArg = None, backend: str = "auto", exclude: Iterable[int] | None = None,
              ) -> MatchResult:
        """ABA's retrieval for one OOD observation (module docstring, steps 1–3).

        ``images`` / ``segmentation``: per camera (H, W, 3) uint8 / (H, W) label ids (``sim``
        backend; ``None`` → ``cv``). ``plans_fn``: the candidates' action plans, an array
        (B, T, 10) in candidate order or a callable ``rows -> (B, T, 10)`` (called once per candidate
        set; cached). ``exclude``: trajectory ids to leave out.
        """
        t0 = time.perf_counter()
        timings: dict[str, float] = {}
        corr = self._resolve(correspondence)
        timings["parse"] = (time.perf_counter() - t0) * 1e3
        t = time.perf_counter()
        cands = self.candidates(proprio, exclude)
        timings["proprio_filter"] = (time.perf_counter() - t) * 1e3
        t = time.perf_counter()
        if corr.features:
            wanted = list(dict.fromkeys([*corr.ood_labels, "robot", FIXTURES.get(self.task or "", "robot")]))
            segs = self.segment_query(images, segmentation, wanted, backend)
            query = QueryMasks.from_segments(segs)
            timings["segment"] = (time.perf_counter() - t) * 1e3
            t = time.perf_counter()
            scores, per = alignment_scores(self.index, cands.rows, query, corr, self.bands,
                                           self.config.camera_weights)
            timings["align"] = (time.perf_counter() - t) * 1e3
        else:  # "pass": no features, rank by proprioceptive distance
            scores, per = np.zeros(len(cands)), np.zeros((len(cands), 0))
            timings["segment"] = timings["align"] = 0.0
        return self._finish("aba", cands, scores, top_m, plans_fn, timings, t0, per, corr)

    def match_policy_embed(self, z: np.ndarray, proprio: np.ndarray, top_m: int = 5, plans_fn: PlansArg = None,
                           exclude: Iterable[int] | None = None) -> MatchResult:
        """PolicyEmbed: rank O_q by cosine similarity of the policy embedding ``z`` (D,)."""
        if self.z is None:
            raise MatcherError("PolicyEmbed needs the embedding bank (z) of the ID rows")
        t0 = time.perf_counter()
        cands = self.candidates(proprio, exclude)
        timings = {"proprio_filter": (time.perf_counter() - t0) * 1e3}
        t = time.perf_counter()
        scores = cosine_scores(np.asarray(z).reshape(-1), self.z[cands.rows])
        timings["score"] = (time.perf_counter() - t) * 1e3
        return self._finish("policy_embed", cands, scores, top_m, plans_fn, timings, t0)

    def match_features(self, query_features: np.ndarray, id_features: np.ndarray | Callable[[np.ndarray], np.ndarray],
                       proprio: np.ndarray, top_m: int = 5, plans_fn: PlansArg = None,
                       exclude: Iterable[int] | None = None, method: str = "dino_embed") -> MatchResult:
        """DINOEmbed-style retrieval on given features: ``query_features`` (D,) or (P, D);
        ``id_features`` all ID rows' (N, …) or a callable ``rows -> (B, …)``."""
        t0 = time.perf_counter()
        cands = self.candidates(proprio, exclude)
        timings = {"proprio_filter": (time.perf_counter() - t0) * 1e3}
        t = time.perf_counter()
        feats = id_features(cands.rows) if callable(id_features) else np.asarray(id_features)[cands.rows]
        scores = cosine_scores(query_features, feats)
        timings["score"] = (time.perf_counter() - t) * 1e3
        return self._finish(method, cands, scores, top_m, plans_fn, timings, t0)


__all__ = [
    "BandMasks",
    "Candidates",
    "Feature",
    "LanguageError",
    "MatchResult",
    "Matcher",
    "MatcherConfig",
    "MatcherError",
    "NoCandidatesError",
    "ProprioMetric",
    "QueryMasks",
    "TrajectoryTable",
    "alignment_scores",
    "behaviour_modes",
    "cosine_scores",
    "iou",
    "iou_packed",
    "mode_entropy",
    "plan_features",
    "popcount",
    "proprio_filter",
    "rank",
    "region_mask",
]
