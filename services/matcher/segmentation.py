"""Semantic segmentation for the matcher: RGB (+ optional simulator labels) → masks per label.

The paper segments OOD and ID images with Grounded Segment Anything (text-prompted). Here a
:class:`Segmenter` backend maps one image to a :class:`SegmentMap` (``label → (H, W) bool``) for the
labels that matter to matching: the task objects, the task fixture (``wiper`` or ``mug``) and the
``robot`` (arm and gripper). ``table`` and ``background`` are never returned as masks.

Backends (``make_segmenter(name, ...)``):

* ``sim`` — :class:`SimSegmenter`: reads the simulator's segmentation render (label ids) and names
  the ids with the label table (``ReplayBuffer.labels`` / ``env.labels``). Exact; needs ``seg``.
* ``cv`` — :class:`ColourSegmenter`: works from the **RGB image alone** (it never looks at ``seg``)
  with OpenCV + numpy, from the catalogue's colours (:mod:`.colour_model`); see the class
  docstring for the method.

Both accept ``labels=`` — the text prompt of a grounded segmenter: the labels to look for (the
matcher passes the labels its correspondence names plus robot and fixture). Without it, a backend
looks for its whole vocabulary (``cv``: every label of the task).

``segment_batch`` returns a label-id image per frame (``(N, H, W) uint8`` in the backend's
``label_table``), the compact form the ID index (``services.matcher.index``) is built from.

How well ``cv`` matches ``sim`` is measured by ``aba bench matcher``.
"""

from __future__ import annotations

import abc
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from aba_domain.catalog import FIXTURES, NON_MASK_LABELS, resolve_catalog

from .colour_model import ColourModel, ColourParams, task_labels

_UNKNOWN = np.uint8(255)  # a pixel no label's colours explain (while segmenting; 0 in the output)


class SegmentationError(ValueError):
    """A backend cannot segment this input (e.g. ``sim`` without a segmentation image)."""


@dataclass(frozen=True)
class SegmentMap:
    """Masks of one image: ``masks[label]`` is an (H, W) bool array; absent labels are empty."""

    masks: Mapping[str, np.ndarray]
    shape: tuple[int, int]

    def mask(self, label: str) -> np.ndarray:
        m = self.masks.get(label)
        return m if m is not None else np.zeros(self.shape, dtype=bool)

    @property
    def labels(self) -> tuple[str, ...]:
        """Labels with a non-empty mask."""
        return tuple(k for k, v in self.masks.items() if v.any())

    def label_image(self, label_ids: Mapping[str, int]) -> np.ndarray:
        """(H, W) uint8 label ids (0 where no mask); later labels win where masks overlap."""
        out = np.zeros(self.shape, dtype=np.uint8)
        for label, m in self.masks.items():
            if label in label_ids:
                out[m] = label_ids[label]
        return out

    @classmethod
    def from_label_image(cls, ids: np.ndarray, label_table: Mapping[int, str],
                         labels: Iterable[str] | None = None) -> SegmentMap:
        ids = np.asarray(ids)
        want = None if labels is None else set(labels)
        masks = {}
        for i in np.unique(ids):
            name = label_table.get(int(i))
            if name is None or name in NON_MASK_LABELS or (want is not None and name not in want):
                continue
            masks[name] = ids == i
        return cls(masks, (int(ids.shape[0]), int(ids.shape[1])))


class Segmenter(abc.ABC):
    """Backend interface: ``segment(rgb, seg=None, labels=None) -> SegmentMap``."""

    name: str = ""
    #: label id → name, for ``segment_batch`` outputs
    label_table: dict[int, str]

    @abc.abstractmethod
    def segment(self, rgb: np.ndarray, seg: np.ndarray | None = None,
                labels: Iterable[str] | None = None) -> SegmentMap:
        """Masks of one (H, W, 3) uint8 RGB image (``seg``: (H, W) simulator label ids, if any)."""

    @abc.abstractmethod
    def segment_batch(self, rgbs: np.ndarray, segs: np.ndarray | None = None,
                      labels: Iterable[str] | None = None) -> np.ndarray:
        """(N, H, W, 3) → (N, H, W) uint8 ids in ``label_table`` (0 = none of the mask labels)."""


class SimSegmenter(Segmenter):
    """The simulator's segmentation render, named with the label table. Requires ``seg``."""

    name = "sim"

    def __init__(self, label_table: Mapping[int, str]) -> None:
        self.label_table = {int(k): str(v) for k, v in label_table.items()}

    def segment(self, rgb: np.ndarray, seg: np.ndarray | None = None,
                labels: Iterable[str] | None = None) -> SegmentMap:
        if seg is None:
            raise SegmentationError("the 'sim' backend needs the simulator's segmentation image "
                                    "(send it, or use the 'cv' backend)")
        seg = np.asarray(seg)
        if seg.ndim != 2 or (rgb is not None and np.asarray(rgb).shape[:2] != seg.shape):
            raise SegmentationError(f"segmentation shape {seg.shape} does not match the image")
        return SegmentMap.from_label_image(seg, self.label_table, labels)

    def segment_batch(self, rgbs: np.ndarray, segs: np.ndarray | None = None,
                      labels: Iterable[str] | None = None) -> np.ndarray:
        if segs is None:
            raise SegmentationError("the 'sim' backend needs the simulator's segmentation images")
        segs = np.asarray(segs, dtype=np.uint8)
        keep = np.zeros(256, dtype=np.uint8)
        want = None if labels is None else set(labels)
        for i, name in self.label_table.items():
            if name not in NON_MASK_LABELS and (want is None or name in want):
                keep[i] = i
        return keep[segs]



class ColourSegmenter(Segmenter):
    """RGB-only segmentation from the catalogue's colours (it never reads the simulator's labels).

    1. **Table.** The table colour of the image (:meth:`ColourModel.table_colour`); pixels within
       ``table_tol`` of it (per channel) are table.
    2. **Colour fit.** Every other pixel takes the candidate label whose colour model
       (:class:`ColourModel`) is nearest, unknown if that distance exceeds ``max_residual``. The
       candidate labels are the prompt (``labels=``) or the task's vocabulary, plus background.
       A pixel with several labels within ``ambiguity`` of its best fit takes the compatible label
       with the most unambiguous pixels ("seeds") in a (2·context+1)² window around it; resolved
       pixels seed the next round, up to ``propagate`` rounds (region growing); still unresolved
       ones keep their best fit.
    3. **Geometry.** Robot and background regions enter the view from the image border: a
       component of those labels that misses the border and is small takes its pixels' next-best
       label. Task objects never touch each other in one scene: each connected component of
       object pixels takes the majority object label (multi-coloured objects such as M&Ms or a
       battery vote as one). Unknown pixels take the majority label of their neighbours.
    """

    name = "cv"

    def __init__(self, task: str, catalog: Any = None, params: ColourParams | None = None) -> None:
        if task not in FIXTURES:
            raise SegmentationError(f"unknown task {task!r}; valid: {', '.join(FIXTURES)}")
        self.task = task
        self.params = params or ColourParams()
        cat = resolve_catalog(catalog)
        self.vocabulary = task_labels(task, cat)
        self.colour_model = ColourModel(task, cat, self.params)
        self.label_table = dict(enumerate(["background", "table", *self.vocabulary]))
        self._ids = {v: k for k, v in self.label_table.items()}
        self._objects = [lb for lb in self.vocabulary if lb not in ("robot", FIXTURES[task])]

    def warm(self) -> ColourSegmenter:
        """Build every label's colour LUT now instead of on first use."""
        for lb in ("background", *self.vocabulary):
            self.colour_model.lut(lb)
        return self

    def label_ids(self, rgb: np.ndarray, labels: Iterable[str] | None = None) -> np.ndarray:
        """(H, W, 3) uint8 RGB → (H, W) uint8 ids in ``label_table`` (background and table
        included), by the steps of the class docstring."""
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[0] < 2 or rgb.shape[1] < 2:
            raise SegmentationError(f"expected an (H, W, 3) RGB image, got shape {rgb.shape}")
        rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
        h, w = rgb.shape[:2]
        wanted = None if labels is None else set(labels)
        want = [lb for lb in self.vocabulary if wanted is None or lb in wanted]
        cand = ("background", *want)
        cand_ids = np.array([self._ids[c] for c in cand], dtype=np.uint8)
        # step 1: the table
        table = np.abs(rgb.astype(np.float32) - self.colour_model.table_colour(rgb)).max(2) <= self.params.table_tol
        lab = np.full((h, w), self._ids["table"], dtype=np.uint8)
        fg = np.flatnonzero(~table.ravel())
        if len(fg) == 0:
            return lab
        # step 2: the colour fit of the other pixels, ambiguous ones resolved by their neighbours
        r = self.colour_model.residuals(rgb.reshape(-1, 3)[fg], cand)  # (P, L)
        best = r.argmin(1)
        choice, known = self._resolve_ambiguous(r, best, fg, (h, w))
        lab.reshape(-1)[fg] = np.where(known, cand_ids[choice], _UNKNOWN)
        # step 3: geometry
        second = self._second_best(r, best, fg, cand_ids, h * w).reshape(h, w)
        self._drop_stray_border_regions(lab, second, cand)
        self._one_label_per_object(lab, want)
        unk = lab == _UNKNOWN
        if unk.any() and self.params.fill_unknown > 0:
            lab = self._fill_unknown(lab, unk, int(_UNKNOWN), self.params.fill_unknown)
        lab[lab == _UNKNOWN] = 0
        return lab

    def _resolve_ambiguous(self, r: np.ndarray, best: np.ndarray, fg: np.ndarray,
                           shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """Step 2 per fit pixel: (candidate index (P,), known (P,) bool) from the residuals
        ``r`` (P, L) of the pixels ``fg`` (P,) (flat indices into an image of ``shape``)."""
        prm = self.params
        h, w = shape
        rbest = r[np.arange(len(fg)), best]
        known = rbest <= prm.max_residual
        compatible = (r <= rbest[:, None] + prm.ambiguity) & known[:, None]  # (P, L)
        seed = known & (compatible.sum(1) == 1)
        amb = known & ~seed
        if not amb.any():
            return best, known
        k = 2 * prm.context + 1
        cur = np.where(seed, best, -1)  # per pixel: resolved candidate index, or -1
        todo = amb.copy()
        for _ in range(max(1, prm.propagate)):
            idx = np.flatnonzero(todo)
            votes = np.zeros((len(idx), r.shape[1]), dtype=np.float32)
            for j in range(r.shape[1]):
                sel = cur == j
                if not sel.any():
                    continue
                sj = np.zeros(h * w, dtype=np.float32)
                sj[fg[sel]] = 1.0
                dens = cv2.boxFilter(sj.reshape(h, w), -1, (k, k), normalize=False,
                                     borderType=cv2.BORDER_CONSTANT).ravel()
                votes[:, j] = np.where(compatible[idx, j], dens[fg[idx]], 0.0)
            got = votes.max(1) > 0
            if not got.any():
                break
            cur[idx[got]] = votes[got].argmax(1)
            todo[idx[got]] = False
            if not todo.any():
                break
        cur = np.where(cur < 0, best, cur)
        return np.where(amb, cur, best), known

    def _second_best(self, r: np.ndarray, best: np.ndarray, fg: np.ndarray, cand_ids: np.ndarray,
                     n: int) -> np.ndarray:
        """(n,) uint8: each fit pixel's next-best label id within ``max_residual``, else unknown."""
        second = np.full(n, _UNKNOWN, dtype=np.uint8)
        if r.shape[1] > 1:
            rows = np.arange(len(fg))
            r2 = r.copy()
            r2[rows, best] = np.inf
            b2 = r2.argmin(1)
            second[fg] = np.where(r2[rows, b2] <= self.params.max_residual, cand_ids[b2], _UNKNOWN)
        return second

    def _drop_stray_border_regions(self, lab: np.ndarray, second: np.ndarray, cand: tuple[str, ...]) -> None:
        """Step 3, in place: a small component of a border label that misses the image border
        takes its pixels' next-best labels ``second`` (H, W)."""
        h, w = lab.shape
        prm = self.params
        for name in prm.border_labels:
            if name not in cand:
                continue
            m = (lab == self._ids[name]).astype(np.uint8)
            if not m.any():
                continue
            n, comp, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
            for k in range(1, n):
                x, y, bw, bh, area = stats[k]
                if not (x == 0 or y == 0 or x + bw == w or y + bh == h) and area < prm.min_border_area:
                    sel = comp == k
                    lab[sel] = second[sel]

    def _one_label_per_object(self, lab: np.ndarray, want: list[str]) -> None:
        """Step 3, in place: each connected region of object pixels takes its majority object label."""
        obj_ids = np.array([self._ids[o] for o in self._objects if o in want], dtype=np.uint8)
        if len(obj_ids) < 2:
            return
        is_obj = np.isin(lab, obj_ids)
        if not is_obj.any():
            return
        n, comp = cv2.connectedComponents(is_obj.astype(np.uint8), connectivity=8)
        flat_c, flat_l = comp[is_obj], lab[is_obj]
        counts = np.zeros((n, 256), dtype=np.int64)
        np.add.at(counts, (flat_c, flat_l), 1)
        lab[is_obj] = counts.argmax(1).astype(np.uint8)[flat_c]

    def _fill_unknown(self, lab: np.ndarray, unk: np.ndarray, unknown_id: int, radius: int) -> np.ndarray:
        """Step 3: unknown pixels ``unk`` take the majority label within ``radius`` (table excluded)."""
        k = 2 * radius + 1
        kernel = np.ones((k, k), np.float32)
        ids = [i for i in np.unique(lab) if i not in (unknown_id, self._ids["table"], 0)]
        if not ids:
            return lab
        votes = np.stack([cv2.filter2D((lab == i).astype(np.float32), -1, kernel, borderType=cv2.BORDER_CONSTANT)
                          for i in ids])
        best = votes.argmax(0)
        has = votes.max(0) > 0
        fill = unk & has
        out = lab.copy()
        out[fill] = np.asarray(ids, dtype=np.uint8)[best[fill]]
        return out

    def segment(self, rgb: np.ndarray, seg: np.ndarray | None = None,
                labels: Iterable[str] | None = None) -> SegmentMap:
        ids = self.label_ids(rgb, labels)  # ``seg`` is deliberately ignored
        return SegmentMap.from_label_image(ids, self.label_table, labels)

    def segment_batch(self, rgbs: np.ndarray, segs: np.ndarray | None = None,
                      labels: Iterable[str] | None = None) -> np.ndarray:
        rgbs = np.asarray(rgbs)
        out = np.zeros(rgbs.shape[:3], dtype=np.uint8)
        mask_ids = np.array([i if n not in NON_MASK_LABELS else 0 for i, n in
                             sorted(self.label_table.items())], dtype=np.uint8)
        for i in range(len(rgbs)):
            out[i] = mask_ids[self.label_ids(rgbs[i], labels)]
        return out




def make_segmenter(name: str, *, task: str | None = None, label_table: Mapping[int, str] | None = None,
                   catalog: Any = None, params: ColourParams | None = None) -> Segmenter:
    """``sim`` (needs ``label_table``) or ``cv`` (needs ``task``)."""
    if name == "sim":
        if label_table is None:
            raise SegmentationError("the 'sim' backend needs the label table")
        return SimSegmenter(label_table)
    if name == "cv":
        if task is None:
            raise SegmentationError("the 'cv' backend needs the task")
        return ColourSegmenter(task, catalog, params)
    raise SegmentationError(f"unknown segmentation backend {name!r}; valid: sim, cv")


__all__ = [
    "ColourSegmenter",
    "SegmentMap",
    "SegmentationError",
    "Segmenter",
    "SimSegmenter",
    "make_segmenter",
]
