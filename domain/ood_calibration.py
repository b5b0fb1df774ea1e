"""The OOD detector's calibration: the threshold λ and how it was obtained, stored as
``<ckpt_dir>/ood_calibration.json`` beside the embedding bank (computed by
``services.detector.detector.calibrate_bank`` from held-out ID episodes)."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

CALIBRATION_FILE = "ood_calibration.json"


@dataclass(frozen=True)
class Calibration:
    """λ and how it was obtained."""

    threshold: float
    alpha: float
    k: int
    n_calibration: int
    heldout_episodes: list[int]
    model_sha256: str = ""

    def save(self, path: Path) -> Path:
        path.write_text(json.dumps(asdict(self), indent=2))
        return path

    @classmethod
    def load(cls, path: Path) -> Calibration:
        try:
            raw = json.loads(path.read_text())
            return cls(**raw)
        except (OSError, ValueError, TypeError) as exc:
            raise ValueError(f"{path}: not a valid OOD calibration ({exc})") from None
