"""The detector service's Zenoh adapter: OOD verdicts per control step (the core: :mod:`.scoring`).

``detector/score`` (Embedding → OODVerdict) scores z against the task's ID embedding bank
(``<checkpoints>/<task>/embedding_bank.npz``) with the calibrated threshold stored beside it
(``ood_calibration.json``; computed from held-out ID episodes and saved on first use when
absent). Every verdict is also published on ``detector/verdict`` for monitors.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from aba_proto.keys import SPEC
from aba_runtime.process import single_threaded_numerics
from aba_runtime.service import Service
from aba_runtime.transport import TransportConfig

from .scoring import Scoring

DEFAULT_CHECKPOINTS = Path("checkpoints")


class DetectorService(Service):
    name = "detector"

    def __init__(self, transport: TransportConfig, namespace: str = "sim0", instance_id: str | None = None,
                 checkpoints: Path = DEFAULT_CHECKPOINTS, alpha: float = 0.05, k: int = 1) -> None:
        super().__init__(transport, namespace, instance_id)
        self.scoring = Scoring(checkpoints, alpha, k)

    def setup(self) -> None:
        single_threaded_numerics()  # one query at a time is fastest; BLAS threads spin-wait on a busy core
        publish = self.publisher(SPEC.detector_verdict)
        self.scoring.preload()
        # scoring takes well under a millisecond: answer on Zenoh's callback thread (no hand-off to
        # a pool thread), and publish the verdict for monitors only once the reply is out
        self.queryable(SPEC.detector_score, self.scoring.handle_score, concurrent=False, after_reply=publish)

    def extra_stats(self) -> dict[str, float]:
        return {k: float(v) for k, v in self.scoring.counts.items()}


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoints", type=Path, default=DEFAULT_CHECKPOINTS,
                        help="folder with one checkpoint folder per task, each with embedding_bank.npz")
    parser.add_argument("--alpha", type=float, default=0.05, help="false-alarm rate for calibrating λ (when not stored)")
    parser.add_argument("--k", type=int, default=1, help="score = k-th nearest neighbour's cosine similarity")


def build(args: argparse.Namespace, transport: TransportConfig) -> DetectorService:
    if not 0 < args.alpha < 1 or args.k < 1:
        raise ValueError("--alpha must be in (0, 1) and --k >= 1")
    return DetectorService(transport, args.namespace, args.instance_id, checkpoints=args.checkpoints, alpha=args.alpha,
                           k=args.k)
