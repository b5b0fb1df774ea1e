"""The matcher worker's Zenoh adapter: one worker of the matcher pool.

Each worker answers ``aba/<ns>/matcher/<id>/match`` (MatchRequest → MatchReply) on its own key and
holds the liveliness token ``aba/<ns>/alive/matcher/<id>``; callers (``aba.runtime.clients.MatcherPool``)
spread requests over the live workers and retry on another when one dies. A worker serves one
request at a time (``workers=1``): the matching is CPU-bound, so parallelism comes from more
worker processes (``aba up --matchers N``), not threads.

The ID side of each task (bank, plans, mask indexes) is loaded once per worker
(``services.matcher.id_side``); ``--preload`` loads it at start-up so the first OOD step is not slow.

Errors (an ``ErrorReply`` with a code; the worker goes on): ``unknown-task``, ``bad-description``
(the expert's text does not parse; the reason lists the accepted forms), ``bad-request``
(mismatched image sizes, unknown ID label, missing segmentation for the ``sim`` backend, ...),
``no-candidates`` (λ_q too tight with ``--on-empty error``), ``unavailable`` (no ID side for the task).
"""

from __future__ import annotations

import argparse
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from aba.domain.catalog import BASE_LABELS, labels_in_view, load_catalog
from aba.runtime.service import RequestError, Service, single_threaded_numerics
from aba.runtime.settings import add_arguments, from_arguments
from aba.runtime.transport import TransportConfig
from aba_proto import MatchReply, MatchRequest
from aba_proto.keys import SPEC
from aba_proto.language import TEMPLATES_HELP, LanguageError
from aba_proto.messages import MATCH_METHODS

from .errors import MatcherError, NoCandidatesError
from .id_side import TaskSide
from .matching import MatcherConfig, MatchResult

DEFAULT_CHECKPOINTS = Path("checkpoints")
DEFAULT_DATA = Path("data")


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


class MatcherService(Service):
    name = "matcher"

    def __init__(self, transport: TransportConfig, namespace: str = "sim0", instance_id: str | None = None,
                 checkpoints: Path = DEFAULT_CHECKPOINTS, data: Path = DEFAULT_DATA,
                 catalog: list[Path] | None = None, config: MatcherConfig | None = None,
                 preload: tuple[str, ...] = (), feature_backbone: str = "efficientnet-lite0",
                 feature_weights: Path | None = None, slow_ms: float = 0.0) -> None:
        super().__init__(transport, namespace, instance_id, workers=1)
        self.root, self.data = Path(checkpoints), Path(data)
        self.catalog = load_catalog(catalog or [])  # a CatalogError stops start-up with the file named
        self.label_table = self.catalog.labels()
        self.config = config or MatcherConfig()
        self.preload = preload
        self.feature_args = (feature_backbone, feature_weights)
        self.slow_ms = float(slow_ms)
        self._sides: dict[str, TaskSide] = {}
        self._lock = threading.Lock()
        self._latency: list[float] = []

    def setup(self) -> None:
        # torch is not imported here: it costs ~0.5 GB per worker and only DINOEmbed needs it
        # (TaskSide.features loads it on the first dino-embed request, with one thread)
        single_threaded_numerics()
        for task in self.preload:  # a task that cannot load is reported and answered with errors later
            try:
                self.side(task).matcher("sim")
            except (RequestError, ValueError, OSError) as exc:
                self.log.error("preloading %s failed: %s", task, exc)
                with self._lock:
                    self._sides.pop(task, None)
        self.queryable(SPEC.matcher_match, self._match, id=self.instance_id)

    def extra_stats(self) -> dict[str, float]:
        lat = self._latency[-200:]
        return {"match_ms_p50": float(np.median(lat)) if lat else 0.0, "tasks_loaded": float(len(self._sides))}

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

    def _match(self, req: MatchRequest | None) -> MatchReply:
        assert req is not None
        t0 = time.perf_counter()
        if self.slow_ms > 0:  # fault injection for tests and benchmarks (--slow-ms)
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
        self._latency.append((time.perf_counter() - t0) * 1e3)
        self.stats[f"method:{req.method}"] += 1
        if result.relaxed:
            self.stats["relaxed"] += 1
        return MatchReply(req.request_id, self.instance_id, **result.reply_fields(), z_hat=z_hat, labels=labels,
                          method=req.method)


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoints", type=Path, default=DEFAULT_CHECKPOINTS,
                        help="folder with one checkpoint folder per task (bank, plans, mask indexes)")
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA,
                        help="folder with <task>.zarr datasets (only for dino-embed and missing indexes)")
    parser.add_argument("--catalog", action="append", type=Path, default=[], help="extra catalogue file (TOML/YAML)")
    add_arguments(parser, MatcherConfig, only=("lambda_q", "on_empty", "n_clusters"))
    parser.add_argument("--preload", action="append", default=None,
                        help="task to load at start-up (repeatable; default: every task with a checkpoint)")
    parser.add_argument("--no-preload", action="store_true", help="load tasks on first request")
    parser.add_argument("--features", default="efficientnet-lite0",
                        help="DINOEmbed backbone: efficientnet-lite0 (offline stand-in) or dinov2:<timm model>")
    parser.add_argument("--feature-weights", type=Path, default=None, help="weights file for a dinov2 backbone")
    parser.add_argument("--slow-ms", type=float, default=0.0, help="fault injection: sleep this long per request")


def build(args: argparse.Namespace, transport: TransportConfig) -> MatcherService:
    if args.slow_ms < 0:
        raise ValueError("--slow-ms must be >= 0")
    if args.no_preload:
        preload: tuple[str, ...] = ()
    elif args.preload:
        preload = tuple(args.preload)
    else:
        preload = tuple(sorted(p.name for p in args.checkpoints.glob("*") if (p / "plan_bank.npz").is_file()))
    config = from_arguments(MatcherConfig, args)
    return MatcherService(transport, args.namespace, args.instance_id, checkpoints=args.checkpoints, data=args.data,
                          catalog=args.catalog, config=config, preload=preload, feature_backbone=args.features,
                          feature_weights=args.feature_weights, slow_ms=args.slow_ms)
