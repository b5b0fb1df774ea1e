"""Proposals: the gateway's guess of a description for an object nobody has described yet, for the
person to confirm with one click or edit ("match pencil with pen").

Evidence, per camera (front and wrist):

* **shape statistics** of the object's mask — length and width (pixels; from the second moments:
  a bar of length L has variance L²/12 along its axis), elongation (length / width), area
  (pixels) and pieces (connected components: a scatter of m&ms is several) — against each ID
  object's masks in the ID data (the checkpoint's mask index, a row per demonstration frame).
  The front camera is fixed, so every ID frame compares; the wrist camera moves with the arm, so
  only ID frames within ``step_window`` control steps of the question's step do (all of them
  when fewer than ``MIN_ROWS`` do). Each statistic is compared in log units, as a robust z-score
  against the ID frames (median, 1.4826·MAD, at least ``min_scale``), and the squared z-scores
  are averaged (a colour statistic's weighted by ``COLOUR_WEIGHT`` and capped at
  ``COLOUR_MAX_Z``²): d² (0 = typical of that ID object).
* **colour statistics** of the object's pixels — median saturation and value (HSV, OpenCV's
  0–255), compared as fractions of full scale (a colour is not a size: in log units a white
  object's saturation 0 and a grey one's 17 would lie 19 deviations apart), at least
  ``COLOUR_MIN_SCALE`` — where the ID side has them: the checkpoint's proposal profile
  (``proposal-profile.npz``, built from the ID demonstrations' images and segmentation by
  ``aba bank``, :meth:`IdProfile.from_dataset`). Without that file the profile comes
  from the mask index alone and only shape compares (the colour columns are NaN and skipped).
* **label similarity** where labels exist: character-trigram overlap of the OOD and ID labels
  ("crumpled napkin" / "crumpled paper"; "pencil" / "pen").

The ID objects are scored ``-d²/2 + label_weight · similarity`` and the scores turned into
probabilities (softmax); the best one's is the proposal's ``confidence``. No proposal when the
evidence is weak: the best is below ``min_confidence`` (``MIN_CONFIDENCE``), or the object's
shape resembles no ID object's (the shape statistics' d² above ``max_d2`` for every one: a novel
object is expected to have a novel colour, so colour ranks the ID objects but does not rule them
all out), or its mask is not in view. An object whose label is an ID label gets the identity
("match pen with pen"). An object a user's catalogue adds is proposed for like any other.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from aba_domain.catalog import BASE_LABELS, TASKS
from aba_domain.mask_index import MaskIndex, MaskIndexError, load_index
from aba_proto import FeedbackRequest

log = logging.getLogger(__name__)

#: the statistics compared, in this order (columns of :attr:`IdProfile.stats`): shape, then colour
SHAPE_STATS = ("length", "width", "elongation", "area", "pieces")
COLOUR_STATS = ("saturation", "value")
STATS = SHAPE_STATS + COLOUR_STATS
#: the ID profile a checkpoint may ship (shape and colour, from its demonstrations)
PROFILE_FILE = "proposal-profile.npz"
PROFILE_VERSION = 1
MIN_PIXELS = 3  # a mask smaller than this says nothing about shape
MIN_ROWS = 20  # ID frames needed for a step-matched wrist reference
COLOUR_MIN_SCALE = 0.08  # of full scale (about 20 of OpenCV's 0–255): the colour statistics' least deviation
#: the weight of a colour statistic's squared z-score against a shape statistic's: a novel object
#: is expected to have a novel colour, and what it does follows its shape more than its colour
COLOUR_WEIGHT = 0.5
#: the most deviations a colour statistic counts (so a white ID object's constant whiteness rules out
#: no coloured object), and a proposal's least confidence; chosen on tuning objects (docs/results/proposals/)
COLOUR_MAX_Z, MIN_CONFIDENCE = 3.0, 0.6
_IS_SHAPE = np.arange(len(STATS)) < len(SHAPE_STATS)


@dataclass(frozen=True)
class Proposal:
    """A proposed description: ``text`` (templated, parses), the OOD object and the ID object it
    pairs, ``confidence`` in [0, 1] and ``why`` (the evidence in words)."""

    text: str
    ood_object: str
    id_object: str
    confidence: float
    why: str


class ProfileError(ValueError):
    """A proposal profile that cannot be built or read; the message names the file."""


def mask_stats(mask: np.ndarray) -> np.ndarray | None:
    """(H, W) bool → (5,) float64 ``SHAPE_STATS`` (length px, width px, elongation, area px,
    pieces), or None when the mask has fewer than ``MIN_PIXELS`` pixels."""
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


def colour_stats(rgb: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB and its (H, W) bool mask → (2,) float64 ``COLOUR_STATS``: the median
    saturation and value (HSV, 0–255) of the masked pixels."""
    px = np.ascontiguousarray(np.asarray(rgb, np.uint8)[np.asarray(mask, bool)]).reshape(-1, 1, 3)
    hsv = cv2.cvtColor(px, cv2.COLOR_RGB2HSV).reshape(-1, 3)
    return np.median(hsv[:, 1:], axis=0).astype(np.float64)


def object_stats(mask: np.ndarray, rgb: np.ndarray | None = None) -> np.ndarray | None:
    """(7,) ``STATS`` of one object in one camera: shape from ``mask``, colour from ``rgb`` (NaN
    without an image of the mask's size); None when the mask is too small to say anything."""
    shape = mask_stats(mask)
    if shape is None:
        return None
    ok = rgb is not None and np.asarray(rgb).shape[:2] == np.asarray(mask).shape
    colour = colour_stats(rgb, mask) if ok else np.full(len(COLOUR_STATS), np.nan)  # type: ignore[arg-type]
    return np.concatenate([shape, colour])


@dataclass
class IdProfile:
    """The ID side of one task: per ID object and camera, the ``STATS`` of its masks over a sample
    of ID frames, ``stats[label][cam]`` (N, 7; colour NaN when built without images), and those
    frames' control steps ``steps[label][cam]`` (N,). ``meta``: where it came from."""

    task: str
    stats: dict[str, dict[str, np.ndarray]]
    steps: dict[str, dict[str, np.ndarray]]
    meta: dict = field(default_factory=dict)

    @property
    def labels(self) -> list[str]:
        return list(self.stats)

    @property
    def has_colour(self) -> bool:
        return any(np.isfinite(a[:, len(SHAPE_STATS):]).any() for cams in self.stats.values() for a in cams.values())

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
                       if (s := object_stats(m)) is not None]
                stats[label][cam] = np.array([s for _, s in got]).reshape(-1, len(STATS))
                where[label][cam] = np.asarray(steps)[[r for r, _ in got]].astype(np.int64)
        return cls(task, stats, where, {"source": "mask index", "colour": False})

    @classmethod
    def from_dataset(cls, dataset: Path, max_rows: int = 3000, seed: int = 0, chunk: int = 512) -> IdProfile:
        """From a replay buffer's images and simulator segmentation: shape and colour of every ID
        object (the buffer's conditions' objects) in up to ``max_rows`` rows drawn at random."""
        from aba_domain.replay_buffer import ReplayBuffer

        buf = ReplayBuffer.open(dataset)
        labels = buf.object_labels()
        ids = {lb: [k for k, v in buf.labels.items() if v == lb] for lb in labels}
        if not labels or not all(ids.values()):
            raise ProfileError(f"{dataset}: no ID objects in its segmentation labels ({sorted(buf.labels.values())})")
        n = buf.n_steps
        rows = np.sort(np.random.default_rng(seed).choice(n, min(max_rows, n), replace=False))
        step_of = buf.episode_index()[1][rows]
        got: dict[str, dict[str, list]] = {lb: {c: [] for c in buf.cameras} for lb in labels}
        for cam in buf.cameras:
            img, seg = buf.data[f"img_{cam}"], buf.data[f"seg_{cam}"]
            for lo in range(0, len(rows), chunk):
                part = rows[lo: lo + chunk]
                rgbs, segs = img.get_orthogonal_selection((part,)), seg.get_orthogonal_selection((part,))
                for k in range(len(part)):
                    for lb in labels:
                        s = object_stats(np.isin(segs[k], ids[lb]), rgbs[k])
                        if s is not None:
                            got[lb][cam].append((int(step_of[lo + k]), s))
        stats = {lb: {c: np.array([s for _, s in v]).reshape(-1, len(STATS)) for c, v in cams.items()}
                 for lb, cams in got.items()}
        steps = {lb: {c: np.array([t for t, _ in v], np.int64) for c, v in cams.items()} for lb, cams in got.items()}
        meta = {"source": "dataset", "colour": True, "dataset": str(dataset), "task": buf.task,
                "dataset_fingerprint": buf.fingerprint(), "rows_sampled": len(rows), "seed": seed}
        return cls(buf.task, stats, steps, meta)

    def save(self, path: Path) -> Path:
        """Write to one ``.npz`` (atomic): ``stats_<i>_<cam>``, ``steps_<i>_<cam>`` per label index i."""
        from aba_domain.npz import save_npz

        cams = sorted({c for v in self.stats.values() for c in v})
        arrays = {}
        for i, lb in enumerate(self.labels):
            for c in cams:
                arrays[f"stats_{i}_{c}"] = self.stats[lb].get(c, np.zeros((0, len(STATS)))).astype(np.float32)
                arrays[f"steps_{i}_{c}"] = self.steps[lb].get(c, np.zeros(0, np.int64)).astype(np.int32)
        meta = dict(self.meta, version=PROFILE_VERSION, task=self.task, labels=self.labels, cameras=cams,
                    stats=list(STATS))
        return save_npz(path, arrays, meta)

    @classmethod
    def load(cls, path: Path, task: str | None = None) -> IdProfile:
        """Read :meth:`save`'s file; ``ProfileError`` names it when it is unreadable, of another
        version or statistics, or (``task``) of another task."""
        from aba_domain.npz import load_npz

        path, arrays, meta = load_npz(path, "proposal profile", ProfileError,
                                      hint=" (build it with `aba bank`)")
        if meta.get("version") != PROFILE_VERSION or meta.get("stats") != list(STATS):
            raise ProfileError(f"{path}: proposal profile version {meta.get('version')} with statistics "
                               f"{meta.get('stats')}; this code reads version {PROFILE_VERSION} with {list(STATS)}")
        if task is not None and meta.get("task") != task:
            raise ProfileError(f"{path}: a proposal profile of {meta.get('task')!r}, not {task!r}")
        try:
            stats = {lb: {c: np.asarray(arrays[f"stats_{i}_{c}"], np.float64) for c in meta["cameras"]}
                     for i, lb in enumerate(meta["labels"])}
            steps = {lb: {c: np.asarray(arrays[f"steps_{i}_{c}"], np.int64) for c in meta["cameras"]}
                     for i, lb in enumerate(meta["labels"])}
        except KeyError as exc:
            raise ProfileError(f"{path}: missing array {exc}") from None
        return cls(str(meta["task"]), stats, steps, meta)

    @classmethod
    def from_checkpoint(cls, ckpt_dir: Path, task: str, backend: str = "sim") -> IdProfile:
        """The checkpoint's ``proposal-profile.npz`` when it ships one (shape and colour), else from
        ``<ckpt_dir>/masks-<backend>.npz`` and the steps of ``embedding_bank.npz`` (rows align; shape only)."""
        ckpt_dir = Path(ckpt_dir)
        if (ckpt_dir / PROFILE_FILE).is_file():
            return cls.load(ckpt_dir / PROFILE_FILE, task)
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


def _units(stats: np.ndarray) -> np.ndarray:
    """(N, 7) ``STATS`` → the units they are compared in: shape in log(1 + x), colour as a
    fraction of full scale (0–255 → 0–1)."""
    k = len(SHAPE_STATS)
    return np.concatenate([np.log(stats[:, :k] + 1.0), stats[:, k:] / 255.0], axis=1)


def appearance_distance(ood: dict[str, np.ndarray], ref: dict[str, np.ndarray], ref_steps: dict[str, np.ndarray],
                        step: int, step_window: int = 5, min_scale: float = 0.15,
                        shape_only: bool = False) -> float | None:
    """Mean squared robust z-score of the OOD object's ``STATS`` per camera (``ood[cam]``, (7,); in
    the units of :func:`_units`, colour weighted by ``COLOUR_WEIGHT`` and capped) against an ID
    object's (``ref[cam]``, (N, 7)), over the statistics both sides have (a NaN column, colour without
    images, is skipped; ``shape_only``: the ``SHAPE_STATS`` alone); None when no camera compares."""
    z2: list[np.ndarray] = []
    for cam, x in ood.items():
        rows, steps = ref.get(cam), ref_steps.get(cam)
        if rows is None or len(rows) == 0:
            continue
        if cam != "front":  # a moving camera: compare frames taken near the same step
            near = np.abs(steps - step) <= step_window
            if near.sum() >= MIN_ROWS:
                rows = rows[near]
        cols = np.isfinite(x) & np.isfinite(rows).all(axis=0)
        if shape_only:
            cols[len(SHAPE_STATS):] = False
        lr, lx = _units(rows)[:, cols], _units(x[None])[0, cols]
        med = np.median(lr, axis=0)
        least, weight, cap = (np.where(_IS_SHAPE, a, b)[cols] for a, b in
                              ((min_scale, COLOUR_MIN_SCALE), (1.0, COLOUR_WEIGHT), (np.inf, COLOUR_MAX_Z ** 2)))
        scale = np.maximum(1.4826 * np.median(np.abs(lr - med), axis=0), least)
        z2.append(weight * np.minimum(((lx - med) / scale) ** 2, cap))
    return float(np.mean(np.concatenate(z2))) if z2 else None


def propose(task: str, request: FeedbackRequest, profile: IdProfile | None = None, min_confidence: float = MIN_CONFIDENCE,
            max_d2: float = 12.0, label_weight: float = 4.0, step_window: int = 5) -> Proposal | None:
    """A description for the OOD object in view (see the module docstring), or None when the
    evidence is weak. ``profile``: the task's ID side (default: the process's :func:`default_proposer`'s)."""
    if profile is None:
        profile = default_proposer().profile(task)
    if profile is None or profile.task != task or not profile.labels:
        return None
    masks = _object_masks(request)
    id_labels = profile.labels
    images = request.images or {}
    seen = {lb: {c: s for c, m in cams.items() if (s := object_stats(m, images.get(c))) is not None}
            for lb, cams in masks.items()}
    seen = {lb: cams for lb, cams in seen.items() if cams}
    if not seen:
        return None
    if all(lb in id_labels for lb in seen):  # only ID objects in view (e.g. on a new background): the identity
        label = max(seen, key=lambda lb: sum(float(s[3]) for s in seen[lb].values()))
        return Proposal(f"match {label} with {label}", label, label, 1.0, f"{label} is an ID object of {task}")
    seen = {lb: cams for lb, cams in seen.items() if lb not in id_labels}
    ood = max(seen, key=lambda lb: sum(float(s[3]) for s in seen[lb].values()))  # the largest object in view
    d2 = {j: appearance_distance(seen[ood], profile.stats[j], profile.steps[j], request.step, step_window)
          for j in id_labels}
    scored = {j: d for j, d in d2.items() if d is not None}
    if not scored:
        return None
    shape = {j: appearance_distance(seen[ood], profile.stats[j], profile.steps[j], request.step, step_window,
                                    shape_only=True) for j in scored}
    sim = {j: label_similarity(ood, j) for j in scored}
    score = np.array([-scored[j] / 2.0 + label_weight * sim[j] for j in scored])
    p = np.exp(score - score.max())
    p /= p.sum()
    names = list(scored)
    best = int(np.argmax(p))
    j, conf = names[best], float(p[best])
    cams = ", ".join(sorted(seen[ood]))
    what = "shape and colour" if profile.has_colour else "shape"
    why = (f"{ood}'s masks ({cams}) are closest in {what} to {j}'s (d² {scored[j]:.1f}; "
           + ", ".join(f"{k} {scored[k]:.1f}" for k in names if k != j) + f"); label similarity {sim[j]:.2f}")
    if min(d for d in shape.values() if d is not None) > max_d2:  # a novel colour is expected, a novel shape is not
        log.info("no proposal for %s: its shape resembles no ID object's (%s)", ood, why)
        return None
    if conf < min_confidence:
        log.info("no proposal for %s: confidence %.2f < %.2f (%s)", ood, conf, min_confidence, why)
        return None
    return Proposal(f"match {ood} with {j}", ood, j, conf, why)


class Proposer:
    """Proposals for every task with a checkpoint under ``checkpoints`` (``<dir>/<task>/``): each
    task's :class:`IdProfile` is built on first use (a second or so) and kept. A task whose files
    are missing or unreadable gets no proposals (logged once)."""

    def __init__(self, checkpoints: Path, min_confidence: float = MIN_CONFIDENCE) -> None:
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
