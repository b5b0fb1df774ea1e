"""The detector service's Zenoh adapter: OOD verdicts per control step.

``detector/score`` (Embedding → OODVerdict) scores z against the task's ID embedding bank
(``<checkpoints>/<task>/embedding_bank.npz``) with the calibrated threshold stored beside it
(``ood_calibration.json``; computed from held-out ID episodes and saved on first use when
absent). Every verdict is also published on ``detector/verdict`` for monitors.
"""

from __future__ import annotations

import argparse
import threading
from pathlib import Path

from aba.domain.embedding_bank import BankError, EmbeddingBank, load_bank
from aba.domain.ood_calibration import CALIBRATION_FILE, Calibration
from aba.runtime.service import RequestError, Service, single_threaded_numerics
from aba.runtime.transport import TransportConfig
from aba_proto import Embedding, OODVerdict
from aba_proto.keys import SPEC

from .detector import OODDetector, calibrate_bank

DEFAULT_CHECKPOINTS = Path("checkpoints")
BANK_FILE = "embedding_bank.npz"


def load_detector(ckpt_dir: Path, alpha: float = 0.05, k: int = 1) -> tuple[OODDetector, EmbeddingBank]:
    """The detector of one task and its bank; the calibration is made and saved when missing."""
    try:
        bank = load_bank(ckpt_dir / BANK_FILE)
    except (BankError, FileNotFoundError, OSError) as exc:
        raise RequestError(f"no usable embedding bank in {ckpt_dir}: {exc} (build it with `aba bank`)",
                           code="no-bank") from None
    cal_path = ckpt_dir / CALIBRATION_FILE
    sha = str(bank.meta.get("model_sha256", ""))
    if cal_path.is_file():
        cal = Calibration.load(cal_path)
        if cal.model_sha256 and sha and cal.model_sha256 != sha:
            raise RequestError(f"{cal_path} was calibrated for another checkpoint; delete it to recalibrate",
                               code="stale-calibration")
    else:
        cal = calibrate_bank(bank, alpha=alpha, k=k)
        cal.save(cal_path)
    return OODDetector(bank.z, cal), bank


class DetectorService(Service):
    name = "detector"

    def __init__(self, transport: TransportConfig, namespace: str = "sim0", instance_id: str | None = None,
                 checkpoints: Path = DEFAULT_CHECKPOINTS, alpha: float = 0.05, k: int = 1) -> None:
        super().__init__(transport, namespace, instance_id)
        self.root, self.alpha, self.k = Path(checkpoints), alpha, k
        self._detectors: dict[str, tuple[OODDetector, EmbeddingBank]] = {}
        self._lock = threading.Lock()

    def setup(self) -> None:
        single_threaded_numerics()  # one query at a time is fastest; BLAS threads spin-wait on a busy core
        self._publish = self.publisher(SPEC.detector_verdict)
        for bank in sorted(self.root.glob(f"*/{BANK_FILE}")):  # load now, not on a control step
            try:
                self.detector(bank.parent.name)
            except RequestError as exc:
                self.log.warning("%s", exc)
        # scoring takes well under a millisecond: answer on Zenoh's callback thread (no hand-off to
        # a pool thread), and publish the verdict for monitors only once the reply is out
        self.queryable(SPEC.detector_score, self._score, concurrent=False, after_reply=self._publish)

    def detector(self, task: str) -> tuple[OODDetector, EmbeddingBank]:
        with self._lock:
            if task not in self._detectors:
                if not task or "/" in task or task.startswith("."):
                    raise RequestError(f"invalid task {task!r}", code="unknown-task")
                self._detectors[task] = load_detector(self.root / task, self.alpha, self.k)
                self.log.info("%s: bank of %d, λ = %.4f", task, len(self._detectors[task][0].bank_unit),
                              self._detectors[task][0].threshold)
            return self._detectors[task]

    def _score(self, msg: Embedding | None) -> OODVerdict:
        assert msg is not None
        det, bank = self.detector(msg.task)
        try:
            scores, ood, nearest = det.score(msg.z)
        except ValueError as exc:
            raise RequestError(str(exc), code="bad-embedding") from None
        row = int(nearest[0])
        verdict = OODVerdict(msg.episode_id, msg.step, score=float(scores[0]), threshold=det.threshold,
                             is_ood=bool(ood[0]), nearest_traj=int(bank.episode[row]), nearest_step=int(bank.step[row]))
        self.stats["ood" if verdict.is_ood else "nominal"] += 1
        return verdict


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
