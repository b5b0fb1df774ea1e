"""The matcher worker's Zenoh adapter: one worker of the matcher pool.

Each worker answers ``aba/<ns>/matcher/<id>/match`` (MatchRequest → MatchReply) on its own key and
holds the liveliness token ``aba/<ns>/alive/matcher/<id>``; callers (``aba_runtime.pool.MatcherPool``)
spread requests over the live workers and retry on another when one dies. A worker serves one
request at a time (``workers=1``): the matching is CPU-bound, so parallelism comes from more
worker processes (``aba up --matchers N``), not threads.

The retrieval itself is the core (:mod:`.retrieval`); ``--preload`` loads a task's ID side at
start-up so the first OOD step is not slow. Errors go back as an ``ErrorReply`` with the core's code.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from aba_proto.keys import SPEC
from aba_runtime.process import single_threaded_numerics
from aba_runtime.service import Service
from aba_runtime.settings import add_arguments, from_arguments
from aba_runtime.transport import TransportConfig

from .matching import MatcherConfig
from .retrieval import Retrieval

DEFAULT_CHECKPOINTS = Path("checkpoints")
DEFAULT_DATA = Path("data")


class MatcherService(Service):
    name = "matcher"

    def __init__(self, transport: TransportConfig, namespace: str = "sim0", instance_id: str | None = None,
                 checkpoints: Path = DEFAULT_CHECKPOINTS, data: Path = DEFAULT_DATA,
                 catalog: list[Path] | None = None, config: MatcherConfig | None = None,
                 preload: tuple[str, ...] = (), feature_backbone: str = "efficientnet-lite0",
                 feature_weights: Path | None = None, slow_ms: float = 0.0) -> None:
        super().__init__(transport, namespace, instance_id, workers=1)
        self.retrieval = Retrieval(self.instance_id, checkpoints, data, catalog, config, feature_backbone,
                                   feature_weights, slow_ms)
        self.preload = preload

    def setup(self) -> None:
        # torch is not imported here: it is large and only DINOEmbed needs it
        # (TaskSide.features loads it on the first dino-embed request, with one thread)
        single_threaded_numerics()
        self.retrieval.preload(self.preload)
        self.queryable(SPEC.matcher_match, self.retrieval.handle_match, id=self.instance_id)

    def extra_stats(self) -> dict[str, float]:
        lat = self.retrieval.latency_ms
        return {**{k: float(v) for k, v in self.retrieval.counts.items()},
                "match_ms_p50": float(np.median(lat)) if lat else 0.0, "tasks_loaded": float(self.retrieval.tasks_loaded)}


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoints", type=Path, default=DEFAULT_CHECKPOINTS,
                        help="folder with one checkpoint folder per task (bank, plans, mask indexes)")
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA,
                        help="folder with <task>.zarr datasets (only for dino-embed and missing indexes)")
    parser.add_argument("--catalog", action="append", type=Path, default=[], help="extra catalogue file (TOML/YAML) or folder of them, repeatable")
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
