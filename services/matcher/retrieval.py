"""The matcher worker's core, without transport: the ID side of each task (loaded once:
``services.matcher.id_side``) and the retrieval for one OOD step (:meth:`Retrieval.handle_match`),
which the Zenoh adapter (:mod:`.service`) serves on the worker's key.

Errors (``RequestError`` with a code; the worker goes on): ``unknown-task``, ``bad-description``
(the expert's text does not parse; the reason lists the accepted forms), ``bad-request``
(mismatched image sizes, unknown ID label, missing segmentation for the ``sim`` backend, ...),
``no-candidates`` (λ_q too tight with ``on_empty="error"``), ``unavailable`` (no ID side for the task).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np

from aba_domain.catalog import BASE_LABELS, labels_in_view, load_catalog
from aba_proto import MatchReply, MatchRequest
from aba_proto.language import TEMPLATES_HELP, LanguageError
from aba_proto.messages import MATCH_METHODS
from aba_runtime.service import RequestError

from .errors import MatcherError, NoCandidatesError
from .id_side import TaskSide
from .matching import MatcherConfig, MatchResult

log = logging.getLogger(__name__)


def labels_seen(side: TaskSide, req: MatchRequest) -> list[str]:
    """Object labels visible in the query (sim: label ids present; cv: non-empty colour masks)."""
    if req.backend == "sim" and req.segmentation:
        return labels_in_view(req.segmentation, side.label_table)
    seg = side.matcher("cv").segmenter("cv")
    names = []
    for img in req.images.values():
        sm = seg.segment(np.asarray(img), None, None)
        names += [lb for lb, m in sm.masks.items() if np.asarray(m).any()]
    return sorted({n for n in names if n and n not in BASE_LABELS})  # scenery, not objects an expert talks about


def match_aba(side: TaskSide, req: MatchRequest) -> tuple[MatchResult, list[str]]:
    """ABA: functional alignment from the expert's description, segmented by ``req.backend``."""
    if req.backend == "sim" and not req.segmentation:
        raise RequestError("the sim backend needs the observation's segmentation", code="bad-request")
    seg = req.segmentation if req.backend == "sim" else None
    result = side.matcher(req.backend).match(req.images, seg, req.proprio, req.description or "pass", req.top_m,
                                             plans_fn=side.plans_of, backend=req.backend)
    return result, labels_seen(side, req)


def match_policy_embed(side: TaskSide, req: MatchRequest) -> tuple[MatchResult, list[str]]:
    """PolicyEmbed: cosine similarity of the policy embedding ``req.z`` within O_q."""
    return side.matcher("sim").match_policy_embed(req.z, req.proprio, req.top_m, plans_fn=side.plans_of), []


def match_dino_embed(side: TaskSide, req: MatchRequest) -> tuple[MatchResult, list[str]]:
    """DINOEmbed: cosine similarity of frozen image features of ``req.images`` within O_q."""
    extractor, feats = side.features()
    q = extractor({c: np.asarray(req.images[c])[None] for c in sorted(req.images)})[0]
    result = side.matcher("sim").match_features(q, lambda rows: feats[rows], req.proprio, req.top_m,
                                                plans_fn=side.plans_of)
    return result, []


#: a ``MatchRequest.method``'s handler: (the ranked candidates, the object labels in view)
Handler = Callable[[TaskSide, MatchRequest], tuple[MatchResult, list[str]]]
HANDLERS: dict[str, Handler] = {
    "aba": match_aba,
    "policy-embed": match_policy_embed,
    "dino-embed": match_dino_embed,
}
if set(HANDLERS) != set(MATCH_METHODS):
    raise RuntimeError(f"the matcher's handlers {sorted(HANDLERS)} must be exactly MATCH_METHODS {MATCH_METHODS}")


class Retrieval:
    """One worker's retrieval over every task under ``checkpoints`` (loaded on first use, or by
    :meth:`preload`). ``slow_ms``: fault injection, each request takes this much longer."""

    def __init__(self, worker_id: str, checkpoints: Path, data: Path, catalog: list[Path] | None = None,
                 config: MatcherConfig | None = None, feature_backbone: str = "efficientnet-lite0",
                 feature_weights: Path | None = None, slow_ms: float = 0.0) -> None:
        self.worker_id, self.root, self.data = worker_id, Path(checkpoints), Path(data)
        self.catalog = load_catalog(catalog or [])  # a CatalogError stops start-up with the file named
        self.label_table = self.catalog.labels()
        self.config = config or MatcherConfig()
        self.feature_args = (feature_backbone, feature_weights)
        self.slow_ms = float(slow_ms)
        self.counts: Counter[str] = Counter()  # requests per method, relaxed filters
        self.latency_ms: list[float] = []
        self._sides: dict[str, TaskSide] = {}
        self._lock = threading.Lock()

    @property
    def tasks_loaded(self) -> int:
        return len(self._sides)

    def preload(self, tasks: tuple[str, ...]) -> None:
        """Load these tasks' ID side now (one that cannot load is logged and answered with errors later)."""
        for task in tasks:
            try:
                self.side(task).matcher("sim")
            except (RequestError, ValueError, OSError) as exc:
                log.error("preloading %s failed: %s", task, exc)
                with self._lock:
                    self._sides.pop(task, None)

    def side(self, task: str) -> TaskSide:
        with self._lock:
            if task not in self._sides:
                if not task or "/" in task or task.startswith(".") or not (self.root / task).is_dir():
                    raise RequestError(f"unknown task {task!r}: no checkpoint folder {self.root / task}",
                                       code="unknown-task")
                try:
                    self._sides[task] = TaskSide(task, self.root / task, self.data, self.label_table, self.config,
                                                 self.catalog, *self.feature_args)
                except (ValueError, OSError) as exc:  # BankError / PlanBankError / MatcherError
                    raise RequestError(f"no usable ID side for {task}: {exc}", code="unavailable") from None
            return self._sides[task]

    def handle_match(self, req: MatchRequest) -> MatchReply:
        """The ranked ID candidates of one OOD step, their modes and ẑ, by ``req.method``."""
        t0 = time.perf_counter()
        if self.slow_ms > 0:
            time.sleep(self.slow_ms / 1e3)
        side = self.side(req.task)
        try:
            result, labels = HANDLERS[req.method](side, req)  # MatchRequest checks method ∈ MATCH_METHODS
        except LanguageError as exc:
            raise RequestError(f"the description does not parse: {exc}\n{TEMPLATES_HELP}",
                               code="bad-description") from None
        except NoCandidatesError as exc:
            raise RequestError(str(exc), code="no-candidates") from None
        except (MatcherError, KeyError, ValueError) as exc:
            raise RequestError(str(exc), code="bad-request") from None
        z_hat = side.z_hat(result.top_rows)
        self.latency_ms.append((time.perf_counter() - t0) * 1e3)
        del self.latency_ms[:-200]
        self.counts[f"method:{req.method}"] += 1
        if result.relaxed:
            self.counts["relaxed"] += 1
        return MatchReply(req.request_id, self.worker_id, **result.reply_fields(), z_hat=z_hat, labels=labels,
                          method=req.method)
