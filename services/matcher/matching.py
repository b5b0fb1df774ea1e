"""ABA's retrieval for one OOD query, vectorised over the candidate axis (paper Sec. 4.2–4.4).

The steps, each in its own module:

1. the proprioceptive filter O_q (:mod:`.proprio`): per ID trajectory the row nearest to the
   current proprioception, kept within λ_q;
2. functional alignment (:mod:`.alignment`): IoU of the expert's corresponding segment regions,
   summed over features and cameras, ranked by that score and then by proprioceptive distance;
3. behaviour modes (:mod:`.modes`): K-means of the candidates' action plans and the entropy of
   the top-M labels.

The baselines rank the same O_q by cosine similarity (:mod:`.baselines`): PolicyEmbed on the
policy embeddings z, DINOEmbed on frozen image features.

:class:`Matcher` holds the indexed ID side of a task (mask index + proprio/episode/step arrays +
optional embeddings) and answers ``match(...)``, ``match_policy_embed(...)`` and
``match_features(...)`` with a :class:`MatchResult` whose ``method`` is the ``MatchRequest.method``
value (``aba_proto.messages.MATCH_METHODS``); transport-free.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from aba_domain.catalog import FIXTURES
from aba_domain.mask_index import MaskIndex
from aba_domain.replay_buffer import ReplayBuffer
from aba_proto.language import Correspondence, parse
from aba_runtime.settings import setting, validate

from .alignment import BandMasks, QueryMasks, alignment_scores, rank
from .baselines import cosine_scores
from .errors import MatcherError
from .index import load_or_build_index
from .modes import behaviour_modes, mode_entropy
from .proprio import Candidates, ProprioMetric, TrajectoryTable, proprio_filter
from .segmentation import Segmenter, SegmentMap, make_segmenter

PlansArg = np.ndarray | Callable[[np.ndarray], np.ndarray] | None


@dataclass
class MatchResult:
    """Ranked candidates (best first) for one query; the first ``top_m`` are O_f."""

    method: str  # the MatchRequest.method value: "aba", "policy-embed" or "dino-embed"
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
    """The matcher's parameters (see the step modules for their meaning), validated on construction."""

    lambda_q: float | None = setting(0.10, "proprioceptive filter radius λ_q in metres (unset: no filter)",
                                     min=1e-6)
    metric: ProprioMetric = field(default_factory=ProprioMetric)
    on_empty: str = setting("relax", "an empty O_q: keep every trajectory's nearest row (relax) or refuse the "
                            "request (error)", choices=("relax", "error"))
    edge_band: float = setting(1.0 / 16.0, "edge band width b as a fraction of the image width", min=1e-3, max=0.5)
    camera_weights: Mapping[str, float] | None = None  # None: every indexed camera, weight 1
    n_clusters: int = setting(2, "behaviour modes n_c", min=1, max=16, flag="--clusters")
    kmeans_seed: int = setting(0, "K-means seed of the behaviour modes", min=0)
    plan_w_rot: float = setting(0.05, "weight of the plans' rotation against their position in the modes", min=0.0)
    mode_cache: int = setting(16, "cached mode labelings (keyed by the candidate rows)", min=0, max=4096)

    def __post_init__(self) -> None:
        validate(self)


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
    def from_dataset(cls, dataset: str, *, index: MaskIndex | None = None,
                     config: MatcherConfig | None = None) -> Matcher:
        """The matcher of a replay buffer: ``index`` (default: the buffer's cached ``sim`` index,
        built when missing) and the buffer's proprio/episode/step; no embeddings."""
        buf = ReplayBuffer.open(dataset)
        index = index or load_or_build_index(dataset)
        proprio = np.asarray(buf.data["state"][:])
        episode, step = buf.episode_index()
        return cls(index, proprio, episode, step, task=str(buf.attrs["task"]), label_table=buf.labels,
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

    def candidates(self, proprio: np.ndarray, exclude: Iterable[int] | None = None) -> Candidates:
        """O_q of the proprioception ``proprio`` (10,) with the configured λ_q (step 1)."""
        return proprio_filter(self.proprio, proprio, self.table, self.config.lambda_q, self.config.metric,
                              self.config.on_empty, exclude)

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
        cached per (callable, candidate rows) for the last ``mode_cache`` candidate sets: the plans
        of ID rows do not depend on the query, so a refinement at the same step reuses them."""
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
                timings: dict[str, float], t0: float, per: np.ndarray | None = None) -> MatchResult:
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
                           None if per is None else per[order].astype(np.float32))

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
        return self._finish("aba", cands, scores, top_m, plans_fn, timings, t0, per)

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
        return self._finish("policy-embed", cands, scores, top_m, plans_fn, timings, t0)

    def match_features(self, query_features: np.ndarray, id_features: np.ndarray | Callable[[np.ndarray], np.ndarray],
                       proprio: np.ndarray, top_m: int = 5, plans_fn: PlansArg = None,
                       exclude: Iterable[int] | None = None) -> MatchResult:
        """DINOEmbed-style retrieval on given features: ``query_features`` (D,) or (P, D);
        ``id_features`` all ID rows' (N, …) or a callable ``rows -> (B, …)``."""
        t0 = time.perf_counter()
        cands = self.candidates(proprio, exclude)
        timings = {"proprio_filter": (time.perf_counter() - t0) * 1e3}
        t = time.perf_counter()
        feats = id_features(cands.rows) if callable(id_features) else np.asarray(id_features)[cands.rows]
        scores = cosine_scores(query_features, feats)
        timings["score"] = (time.perf_counter() - t) * 1e3
        return self._finish("dino-embed", cands, scores, top_m, plans_fn, timings, t0)


__all__ = ["MatchResult", "Matcher", "MatcherConfig", "PlansArg"]
