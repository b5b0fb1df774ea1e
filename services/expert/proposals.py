"""Proposals: the gateway's guess of a description for an object nobody has described yet, for the
person to confirm with one click or edit ("match pencil with pen").

Evidence, per camera (front and wrist):

* **shape statistics** of the object's mask — length and width (pixels; from the second moments:
  a bar of length L has variance L²/12 along its axis), elongation (length / width), area
  (pixels) and pieces (connected components: a scatter of m&ms is several) — compared with the
  same statistics of each ID object's masks in the ID data (the checkpoint's mask index, one
  row per demonstration frame). The front camera is fixed, so every ID frame compares; the wrist
  camera moves with the arm, so only ID frames within ``step_window`` control steps of the
  question's step do (all of them when fewer than ``MIN_ROWS`` do). Each statistic is compared
  in log units, as a robust z-score against the ID frames (median, 1.4826·MAD, at least
  ``min_scale``), and the squared z-scores are averaged: d² (0 = typical of that ID object).
* **label similarity** where labels exist: character-trigram overlap of the OOD and ID labels
  ("crumpled napkin" / "crumpled paper"; "pencil" / "pen").

The ID objects are scored ``-d²/2 + label_weight · similarity`` and the scores turned into
probabilities (softmax); the best one's is the proposal's ``confidence``. No proposal when the
evidence is weak: the best is below ``min_confidence``, or the object resembles no ID object
(its d² above ``max_d2``), or its mask is not in view. An object whose label is an ID label gets
the identity ("match pen with pen"). The ID side needs only the mask index, so an object a
user's catalogue adds is proposed for like any other: its masks come with the question.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from aba.domain.catalog import BASE_LABELS, TASKS
from aba.domain.mask_index import MaskIndex, MaskIndexError, load_index
from aba_proto import FeedbackRequest

log = logging.getLogger(__name__)

#: the statistics compared, in this order (columns of :attr:`IdProfile.stats`)
STATS = ("length", "width", "elongation", "area", "pieces")
MIN_PIXELS = 3  # a mask smaller than this says nothing about shape
MIN_ROWS = 20  # ID frames needed for a step-matched wrist reference


@dataclass(frozen=True)
class Proposal:
    """A proposed description: ``text`` (templated, parses), the OOD object and the ID object it
    pairs, ``confidence`` in [0, 1] and ``why`` (the evidence in words)."""

    text: str
    ood_object: str
    id_object: str
    confidence: float
    why: str


def mask_stats(mask: np.ndarray) -> np.ndarray | None:
    """(H, W) bool → (5,) float64 ``STATS`` (length px, width px, elongation, area px, pieces), or
    None when the mask has fewer than ``MIN_PIXELS`` pixels."""
    m = np.asarray(mask, bool)
    area = int(m.sum())
    if area < MIN_PIXELS:
        return None
    ys, xs = np.nonzero(m)
    cov = np.cov(np.stack([xs, ys]).astype(np.float64))
    ev = np.sort(np.linalg.eigvalsh(cov))[::-1]
    length, width = (float(np.sqrt(12.0 * max(e, 1.0 / 12.0))) for e in ev)  # ≥ 1 pixel
    pieces = cv2.connectedComponents(m.astype(np.uint8), connectivity=8)[0] - 1
    return np.array([length, width, length / width, float(area), float(pieces)])


@dataclass
class IdProfile:
    """The ID side of one task: per ID object and camera, the ``STATS`` of its masks over a sample
    of ID frames, ``stats[label][cam]`` (N, 5), and those frames' control steps ``steps[label][cam]`` (N,)."""

    task: str
    stats: dict[str, dict[str, np.ndarray]]
    steps: dict[str, dict[str, np.ndarray]]

    @property
    def labels(self) -> list[str]:
        return list(self.stats)

    @classmethod
    def from_index(cls, task: str, index: MaskIndex, steps: np.ndarray, max_rows: int = 3000,
                   seed: int = 0) -> IdProfile:
        """From a mask index and each row's step in its episode (the embedding bank's ``step``)."""
        if len(steps) != len(index):
            raise MaskIndexError(f"{task}: {len(steps)} steps for {len(index)} mask-index rows")
        rng = np.random.default_rng(seed)
        stats: dict[str, dict[str, np.ndarray]] = {}
        where: dict[str, dict[str, np.ndarray]] = {}
        for li, label in enumerate(index.labels):
            if label in BASE_LABELS:
                continue
            stats[label], where[label] = {}, {}
            for ci, cam in enumerate(index.cameras):
                rows = np.nonzero(index.area[:, ci, li] >= MIN_PIXELS)[0]
                if len(rows) > max_rows:
                    rows = np.sort(rng.choice(rows, max_rows, replace=False))
                got = [(r, s) for r, m in zip(rows, index.masks(rows, cam, label), strict=True)
                       if (s := mask_stats(m)) is not None]
                stats[label][cam] = np.array([s for _, s in got]).reshape(-1, len(STATS))
                where[label][cam] = np.asarray(steps)[[r for r, _ in got]].astype(np.int64)
        return cls(task, stats, where)

    @classmethod
    def from_checkpoint(cls, ckpt_dir: Path, task: str, backend: str = "sim") -> IdProfile:
        """From ``<ckpt_dir>/masks-<backend>.npz`` and the steps of ``embedding_bank.npz`` (rows align)."""
        ckpt_dir = Path(ckpt_dir)
        index = load_index(ckpt_dir / f"masks-{backend}.npz")
        bank = ckpt_dir / "embedding_bank.npz"
        try:
            with np.load(bank, allow_pickle=False) as f:
                steps = np.asarray(f["step"])
        except (OSError, KeyError, ValueError) as exc:
            raise MaskIndexError(f"{bank}: no row steps for the proposals ({exc})") from None
        return cls.from_index(task, index, steps)


def label_similarity(a: str, b: str) -> float:
    """Jaccard overlap of the padded character trigrams of two labels, in [0, 1]."""
    def grams(s: str) -> set[str]:
        s = f" {' '.join(s.lower().split())} "
        return {s[i: i + 3] for i in range(len(s) - 2)}

    ga, gb = grams(a), grams(b)
    return len(ga & gb) / max(1, len(ga | gb))


def _object_masks(request: FeedbackRequest) -> dict[str, dict[str, np.ndarray]]:
    """label → camera → (H, W) bool mask, for the labels in view that the segmentation names."""
    if not request.segmentation or not request.label_names:
        return {}
    out: dict[str, dict[str, np.ndarray]] = {}
    for label in request.labels:
        ids = [i for i, n in enumerate(request.label_names) if n == label]
        if not ids or label in BASE_LABELS:
            continue
        out[label] = {cam: np.isin(seg, ids) for cam, seg in request.segmentation.items()}
    return out


def shape_distance(ood: dict[str, np.ndarray], ref: dict[str, np.ndarray], ref_steps: dict[str, np.ndarray],
                   step: int, step_window: int = 5, min_scale: float = 0.15) -> float | None:
    """Mean squared robust z-score (log units) of the OOD object's ``STATS`` per camera (``ood[cam]``,
    (5,)) against an ID object's (``ref[cam]``, (N, 5)); None when no camera compares."""
    z2: list[np.ndarray] = []
    for cam, x in ood.items():
        rows, steps = ref.get(cam), ref_steps.get(cam)
        if rows is None or len(rows) == 0:
            continue
        if cam != "front":  # a moving camera: compare frames taken near the same step
            near = np.abs(steps - step) <= step_window
            if near.sum() >= MIN_ROWS:
                rows = rows[near]
        lr, lx = np.log(rows + 1.0), np.log(x + 1.0)
        med = np.median(lr, axis=0)
        scale = np.maximum(1.4826 * np.median(np.abs(lr - med), axis=0), min_scale)
        z2.append(((lx - med) / scale) ** 2)
    return float(np.mean(np.concatenate(z2))) if z2 else None


def propose(task: str, request: FeedbackRequest, profile: IdProfile | None = None, min_confidence: float = 0.75,
            max_d2: float = 12.0, label_weight: float = 4.0, step_window: int = 5) -> Proposal | None:
    """A description for the OOD object in view (see the module docstring), or None when the
    evidence is weak. ``profile``: the task's ID side (default: the process's :func:`default_proposer`'s)."""
    if profile is None:
        profile = default_proposer().profile(task)
    if profile is None or profile.task != task or not profile.labels:
        return None
    masks = _object_masks(request)
    id_labels = profile.labels
    seen = {lb: {c: s for c, m in cams.items() if (s := mask_stats(m)) is not None} for lb, cams in masks.items()}
    seen = {lb: cams for lb, cams in seen.items() if cams}
    if not seen:
        return None
    if all(lb in id_labels for lb in seen):  # only ID objects in view (e.g. on a new background): the identity
        label = max(seen, key=lambda lb: sum(float(s[3]) for s in seen[lb].values()))
        return Proposal(f"match {label} with {label}", label, label, 1.0, f"{label} is an ID object of {task}")
    seen = {lb: cams for lb, cams in seen.items() if lb not in id_labels}
    ood = max(seen, key=lambda lb: sum(float(s[3]) for s in seen[lb].values()))  # the largest object in view
    d2 = {j: shape_distance(seen[ood], profile.stats[j], profile.steps[j], request.step, step_window)
          for j in id_labels}
    scored = {j: d for j, d in d2.items() if d is not None}
    if not scored:
        return None
    sim = {j: label_similarity(ood, j) for j in scored}
    score = np.array([-scored[j] / 2.0 + label_weight * sim[j] for j in scored])
    p = np.exp(score - score.max())
    p /= p.sum()
    names = list(scored)
    best = int(np.argmax(p))
    j, conf = names[best], float(p[best])
    cams = ", ".join(sorted(seen[ood]))
    why = (f"{ood}'s masks ({cams}) are closest in shape to {j}'s (d² {scored[j]:.1f}; "
           + ", ".join(f"{k} {scored[k]:.1f}" for k in names if k != j) + f"); label similarity {sim[j]:.2f}")
    if scored[j] > max_d2:
        log.info("no proposal for %s: it resembles no ID object (%s)", ood, why)
        return None
    if conf < min_confidence:
        log.info("no proposal for %s: confidence %.2f < %.2f (%s)", ood, conf, min_confidence, why)
        return None
    return Proposal(f"match {ood} with {j}", ood, j, conf, why)


class Proposer:
    """Proposals for every task with a checkpoint under ``checkpoints`` (``<dir>/<task>/``): each
    task's :class:`IdProfile` is built on first use (a second or so) and kept. A task whose files
    are missing or unreadable gets no proposals (logged once)."""

    def __init__(self, checkpoints: Path, min_confidence: float = 0.75) -> None:
        self.checkpoints = Path(checkpoints)
        self.min_confidence = min_confidence
        self._profiles: dict[str, IdProfile | None] = {}
        self._lock = threading.Lock()

    def profile(self, task: str) -> IdProfile | None:
        if task not in TASKS:  # a name from the wire never becomes a path
            return None
        with self._lock:
            if task not in self._profiles:
                try:
                    self._profiles[task] = IdProfile.from_checkpoint(self.checkpoints / task, task)
                except (MaskIndexError, OSError, ValueError) as exc:
                    log.warning("no proposals for %s: %s", task, exc)
                    self._profiles[task] = None
            return self._profiles[task]

    def propose(self, request: FeedbackRequest) -> Proposal | None:
        profile = self.profile(request.task)
        return None if profile is None else propose(request.task, request, profile, self.min_confidence)

    def warm_up(self) -> None:
        """Build the profile of every task that has a checkpoint folder."""
        for task in TASKS:
            if (self.checkpoints / task).is_dir():
                self.profile(task)


_DEFAULT: Proposer | None = None
_DEFAULT_LOCK = threading.Lock()


def default_proposer(checkpoints: Path | None = None) -> Proposer:
    """The process's shared :class:`Proposer`; ``checkpoints`` (the gateway's ``--checkpoints``)
    replaces it with one reading that folder. Default folder: ``checkpoints``."""
    global _DEFAULT
    with _DEFAULT_LOCK:
        if checkpoints is not None and (_DEFAULT is None or _DEFAULT.checkpoints != Path(checkpoints)):
            _DEFAULT = Proposer(Path(checkpoints))
        if _DEFAULT is None:
            _DEFAULT = Proposer(Path("checkpoints"))
        return _DEFAULT
