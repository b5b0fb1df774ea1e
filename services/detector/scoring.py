"""The detector service's core, without transport: the detector of each task, loaded on first use
from ``<checkpoints>/<task>/`` (its embedding bank and the calibration beside it), and the
verdict on one embedding (:meth:`Scoring.handle_score`), which the Zenoh adapter (:mod:`.service`)
serves on ``detector/score``."""

from __future__ import annotations

import logging
import threading
from collections import Counter
from pathlib import Path

from aba_domain.embedding_bank import BANK_FILE, BankError, EmbeddingBank, load_bank
from aba_domain.ood_calibration import CALIBRATION_FILE, Calibration
from aba_proto import Embedding, OODVerdict
from aba_runtime.service import RequestError

from .detector import OODDetector, calibrate_bank

log = logging.getLogger(__name__)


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


class Scoring:
    """Every task's detector under ``root`` (``alpha``, ``k``: the calibration's, when it is made)."""

    def __init__(self, root: Path, alpha: float = 0.05, k: int = 1) -> None:
        self.root, self.alpha, self.k = Path(root), alpha, k
        self.counts: Counter[str] = Counter()  # verdicts: ood, nominal
        self._detectors: dict[str, tuple[OODDetector, EmbeddingBank]] = {}
        self._lock = threading.Lock()

    def preload(self) -> None:
        """Load every task with a bank now, not on a control step (one that fails is logged)."""
        for bank in sorted(self.root.glob(f"*/{BANK_FILE}")):
            try:
                self.detector(bank.parent.name)
            except RequestError as exc:
                log.warning("%s", exc)

    def detector(self, task: str) -> tuple[OODDetector, EmbeddingBank]:
        with self._lock:
            if task not in self._detectors:
                if not task or "/" in task or task.startswith("."):
                    raise RequestError(f"invalid task {task!r}", code="unknown-task")
                self._detectors[task] = load_detector(self.root / task, self.alpha, self.k)
                log.info("%s: bank of %d, λ = %.4f", task, len(self._detectors[task][0].bank_unit),
                         self._detectors[task][0].threshold)
            return self._detectors[task]

    def handle_score(self, msg: Embedding) -> OODVerdict:
        """The verdict on ``msg.z`` (its step's embedding) against the task's ID bank."""
        det, bank = self.detector(msg.task)
        try:
            scores, ood, nearest = det.score(msg.z)
        except ValueError as exc:
            raise RequestError(str(exc), code="bad-embedding") from None
        row = int(nearest[0])
        verdict = OODVerdict(msg.episode_id, msg.step, score=float(scores[0]), threshold=det.threshold,
                             is_ood=bool(ood[0]), nearest_traj=int(bank.episode[row]), nearest_step=int(bank.step[row]))
        self.counts["ood" if verdict.is_ood else "nominal"] += 1
        return verdict
