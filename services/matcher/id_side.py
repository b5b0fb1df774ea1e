"""The ID side of one task, as a matcher worker holds it: everything loaded once, per task.

From the task's checkpoint folder (``<checkpoints>/<task>/``):

* ``embedding_bank.npz`` — z (N, D), trajectory/step layout, proprioception (``services.policy``);
* ``plan_bank.npz`` — the policy's plan (N, Tp, 10) for every row, one shared noise
  (``aba_domain.plan_bank``), for the behaviour modes;
* ``masks-<backend>.npz`` — the packed ID segmentation index of that backend (``sim`` or ``cv``,
  ``services.matcher.index``), built by ``aba bank``; when it is absent the index is built from the
  dataset ``<data>/<task>.zarr`` (and cached next to it).

The DINOEmbed features (``services.matcher.features``, ``services.matcher.feature_bank``) are
computed from the dataset's images on first use and cached next to the dataset (they are too
large to ship).

``z_hat(rows)`` is the intervention's ẑ: the mean over the retrieved rows of their embedding
histories (To, D), oldest first.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from aba_domain.embedding_bank import EmbeddingBank, load_bank
from aba_domain.mask_index import MaskIndexError, episode_digest, load_index
from aba_domain.plan_bank import load_plans

from .errors import MatcherError
from .index import load_or_build_index
from .matching import Matcher, MatcherConfig
from .segmentation import make_segmenter

log = logging.getLogger(__name__)
BACKENDS = ("sim", "cv")


def mask_index_path(ckpt_dir: Path, backend: str) -> Path:
    return Path(ckpt_dir) / f"masks-{backend}.npz"


def bank_episode_ends(bank: EmbeddingBank) -> np.ndarray:
    """The replay buffer's ``episode_ends`` rebuilt from the bank's (sorted) episode column."""
    ep = np.asarray(bank.episode)
    return np.r_[np.flatnonzero(np.diff(ep)) + 1, len(ep)].astype(np.int64)


class TaskSide:
    """Bank, plans, per-backend matchers and (lazily) DINOEmbed features of one task."""

    def __init__(self, task: str, ckpt_dir: Path, data_dir: Path, label_table: Mapping[int, str],
                 config: MatcherConfig | None = None, catalog: Any = None,
                 feature_backbone: str = "efficientnet-lite0", feature_weights: Path | None = None) -> None:
        self.task, self.ckpt_dir, self.data_dir = task, Path(ckpt_dir), Path(data_dir)
        self.label_table = dict(label_table)
        self.config = config or MatcherConfig()
        self.catalog = catalog
        self.bank = load_bank(self.ckpt_dir)
        if self.bank.meta.get("task") not in (None, task):
            raise MatcherError(f"{self.ckpt_dir}: bank is for task {self.bank.meta.get('task')!r}, not {task!r}")
        self.plans = load_plans(self.ckpt_dir, expect_rows=len(self.bank),
                                expect_model_sha256=self.bank.meta.get("model_sha256"))
        self._expect = {"rows": len(self.bank), "episodes_digest": episode_digest(bank_episode_ends(self.bank))}
        self._matchers: dict[str, Matcher] = {}
        self._features: tuple[Any, np.ndarray] | None = None
        self._feature_args = (feature_backbone, feature_weights)
        self._lock = threading.Lock()

    @property
    def dataset(self) -> Path:
        return self.data_dir / f"{self.task}.zarr"

    def plans_of(self, rows: np.ndarray) -> np.ndarray:
        """(B,) rows → (B, Tp, 10) float32 plans (the matcher's ``plans_fn``)."""
        return self.plans[np.asarray(rows, dtype=np.int64)].astype(np.float32)

    def z_hat(self, rows: np.ndarray) -> np.ndarray:
        """ẑ (To, D) float32: the mean embedding history of ``rows``."""
        return self.bank.history(np.asarray(rows, dtype=np.int64)).mean(0).astype(np.float32)

    def matcher(self, backend: str) -> Matcher:
        """The matcher on the ``backend`` index (loaded on first use)."""
        if backend not in BACKENDS:
            raise MatcherError(f"unknown segmentation backend {backend!r}; valid: {', '.join(BACKENDS)}")
        with self._lock:
            if backend not in self._matchers:
                path = mask_index_path(self.ckpt_dir, backend)
                try:
                    index = load_index(path, self._expect)
                except (MaskIndexError, FileNotFoundError, OSError) as exc:
                    if not self.dataset.exists():
                        raise MatcherError(f"no usable {backend} mask index for {self.task} ({exc}) and no dataset "
                                           f"{self.dataset} to build it from (run `aba collect` and `aba bank`)") from None
                    log.warning("%s; building the index from %s", exc, self.dataset)
                    index = load_or_build_index(self.dataset, backend=backend)
                    if len(index) != len(self.bank):
                        raise MatcherError(f"{self.dataset} has {len(index)} rows, the bank {len(self.bank)}") from None
                seg = make_segmenter(backend, task=self.task, label_table=self.label_table, catalog=self.catalog)
                self._matchers[backend] = Matcher(index, self.bank.proprio, self.bank.episode, self.bank.step,
                                                  task=self.task, label_table=self.label_table, z=self.bank.z,
                                                  config=self.config, segmenters={backend: seg})
                log.info("%s: %s index of %d rows loaded", self.task, backend, len(index))
            return self._matchers[backend]

    def features(self) -> tuple[Any, np.ndarray]:
        """(extractor, ID features (N, P, D)) for DINOEmbed; computed from the dataset on first use."""
        with self._lock:
            if self._features is None:
                # torch and the backbones load with the first dino-embed request, not with this module
                from .feature_bank import load_or_build_feature_bank
                from .features import make_extractor

                if not self.dataset.exists():
                    raise MatcherError(f"dino-embed needs the dataset {self.dataset} to compute ID features "
                                       "(run `aba collect`)")
                import torch

                torch.set_num_threads(1)  # a worker serves one request at a time (see the service)
                extractor = make_extractor(*self._feature_args)
                feats = load_or_build_feature_bank(self.dataset, extractor)
                if len(feats) != len(self.bank):
                    raise MatcherError(f"{self.dataset} has {len(feats)} rows, the bank {len(self.bank)}")
                self._features = (extractor, feats)
            return self._features
