"""Semantic segmentation for the matcher: RGB (+ optional simulator labels) → masks per label.

The paper segments OOD and ID images with Grounded Segment Anything (text-prompted). Here a
:class:`Segmenter` backend maps one image to a :class:`SegmentMap` (``label → (H, W) bool``) for the
labels that matter to matching: the task objects, the task fixture (``wiper`` or ``mug``) and the
``robot`` (arm and gripper). ``table`` and ``background`` are never returned as masks.

Backends (``make_segmenter(name, ...)``):

* ``sim`` — :class:`SimSegmenter`: reads the simulator's segmentation render (label ids) and names
  the ids with the label table (``ReplayBuffer.labels`` / ``env.labels``). Exact; needs ``seg``.
* ``cv`` — :class:`ColourSegmenter`: works from the **RGB image alone** (it never looks at ``seg``)
  with OpenCV + numpy, from the catalogue's colours; see the class docstring for the method.

Both accept ``labels=`` — the text prompt of a grounded segmenter: the labels to look for (the
matcher passes the labels its correspondence names plus robot and fixture). Without it, a backend
looks for its whole vocabulary (``cv``: every label of the task).

``segment_batch`` returns a label-id image per frame (``(N, H, W) uint8`` in the backend's
``label_table``), the compact form the ID index (``services.matcher.index``) is built from.

How well ``cv`` matches ``sim`` is measured by ``aba bench matcher`` (:mod:`aba.app.bench_matcher`).
"""

from __future__ import annotations

import abc
import logging
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from aba.domain import palette
from aba.domain.catalog import FIXTURES, NON_MASK_LABELS, resolve_catalog

log = logging.getLogger(__name__)

# colour models (0…1 RGB + the material's specular) of the scene parts that are not catalogue
# entries; the floor is lit, the (unlit) sky gradient has no highlights. Shading ranges (k) per
# background colour: the floor is lit, the sky is not.
ROBOT_RGB = ((*palette.ROBOT_RGB, palette.DEFAULT_SPECULAR),)
WIPER_RGB = ((*palette.WIPER_HANDLE_RGB, palette.DEFAULT_SPECULAR), (*palette.WIPER_BLADE_RGB, palette.DEFAULT_SPECULAR))
MUG_RGB = ((*palette.MUG_RGB, palette.DEFAULT_SPECULAR),)
BACKGROUND_RGB = ((*palette.FLOOR_RGB, 0.0), (*palette.SKY_RGB[0], 0.0), (*palette.SKY_RGB[1], 0.0),
                  (*palette.SKY_MID_RGB[0], 0.0), (*palette.SKY_MID_RGB[1], 0.0))
BACKGROUND_SHADE = ((0.6, 1.6), (0.85, 1.15), (0.85, 1.15), (0.85, 1.15), (0.85, 1.15))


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

    def segment_batch(self, rgbs: np.ndarray, segs: np.ndarray | None = None,
                      labels: Iterable[str] | None = None) -> np.ndarray:
        """(N, H, W, 3) → (N, H, W) uint8 ids in ``label_table`` (0 = none of the mask labels)."""
        ids = {v: k for k, v in self.label_table.items()}
        out = np.zeros(np.asarray(rgbs).shape[:3], dtype=np.uint8)
        for i in range(len(out)):
            out[i] = self.segment(rgbs[i], None if segs is None else segs[i], labels).label_image(ids)
        return out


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


# ----------------------------------------------------------------------------- the cv backend
@dataclass(frozen=True)
class ColourParams:
    """Tuning of :class:`ColourSegmenter` (RGB levels 0…255 unless noted)."""

    shade_lo: float = 0.30  # diffuse shading factor range k (rendered ≈ min(255, 255·(k·albedo + s)))
    shade_hi: float = 1.60
    spec_scale: float = 0.4  # white highlight term s ∈ [0, spec_scale · the material's specular]
    max_residual: float = 24.0  # a pixel farther than this from every label's colour model is unknown
    min_part_share: float = 0.10  # object parts with less of the object's surface are not modelled
    table_tol: float = 14.0  # max |Δ| per channel from the estimated table colour → table
    table_min_frac: float = 0.04  # a catalogue background must cover this much of the image
    border_labels: tuple[str, ...] = ("robot", "background")  # their components touch the image border
    min_border_area: int = 30  # a smaller border-label component that misses the border is re-labelled
    fill_unknown: int = 1  # unknown pixels take their neighbours' majority label within this radius
    ambiguity: float = 6.0  # labels within this of a pixel's best fit are compatible with it
    context: int = 4  # window radius (px) of the seed vote that resolves ambiguous pixels
    propagate: int = 1  # rounds of that vote (resolved pixels seed the next round)


def task_labels(task: str, catalog: Any = None) -> list[str]:
    """The labels the ``cv`` backend looks for in a task: robot, the fixture and every catalogue
    object of the task (ID and OOD)."""
    cat = resolve_catalog(catalog)
    objs = list(dict.fromkeys(o.label for o in cat.objects.values() if o.task == task))
    return ["robot", FIXTURES[task], *objs]


def _part_area(part: Any) -> float:
    """Rough surface area of a catalogue part (m²), to weigh its colour's share of the object."""
    sz = part.size
    if part.shape == "sphere":
        return 4 * np.pi * sz[0] ** 2
    if part.shape == "ellipsoid":
        a, b, c = sz
        p = 1.6
        return 4 * np.pi * (((a * b) ** p + (a * c) ** p + (b * c) ** p) / 3) ** (1 / p)
    if part.shape == "box":
        hx, hy, hz = sz
        return 8 * (hx * hy + hy * hz + hx * hz)
    if part.shape == "triangle":
        return np.sqrt(3) / 2 * sz[0] ** 2
    if part.shape == "cone":
        r, h = sz
        return np.pi * r * np.hypot(r, 2 * h)
    r, h = sz  # cylinder, capsule, hexagon, octagon
    return 2 * np.pi * r * 2 * h + 2 * np.pi * r * r


def _label_colours(task: str, catalog: Any = None, min_part_share: float = 0.0,
                   ) -> dict[str, list[tuple[float, float, float, float]]]:
    """Albedos per label: the catalogue's visible part colours of each task object (parts under
    ``min_part_share`` of the object's surface left out), and the scene's own colours."""
    cat = resolve_catalog(catalog)
    colours: dict[str, list[tuple[float, float, float, float]]] = {
        "robot": list(ROBOT_RGB), "background": list(BACKGROUND_RGB),
        FIXTURES[task]: list(WIPER_RGB if task == "sweep-trash" else MUG_RGB),
    }
    for obj in cat.objects.values():
        if obj.task != task:
            continue
        cols = colours.setdefault(obj.label, [])
        parts = [pt for pt in obj.parts if pt.role != "collision"]
        areas = np.array([_part_area(pt) for pt in parts])
        for j, part in enumerate(parts):
            if j == 0 and obj.piece_rgba:
                cols.extend((*c[:3], part.specular) for c in obj.piece_rgba)
            elif areas[j] >= min_part_share * areas.sum() or len(parts) == 1:
                cols.append((*part.rgba[:3], part.specular))
    return {k: list(dict.fromkeys(v)) for k, v in colours.items()}


_LUT_BITS = 6  # colour LUT resolution: 2**6 levels per channel (bins of 4 RGB levels)
_LUT_MAX = 64.0  # distances beyond this are stored as 255 ("far"); well above max_residual


def _colour_lut(albedos: Sequence[tuple[float, float, float, float]], prm: ColourParams,
                shade: Sequence[tuple[float, float]] | None = None) -> np.ndarray:
    """(64³,) uint8: distance (RGB levels, ≤ 255) from each colour bin's centre to the nearest
    rendered colour min(255, 255·(k·c + s)) of the albedos (r, g, b, specular),
    k ∈ ``shade[i]`` (default [shade_lo, shade_hi]), s ∈ [0, spec_scale · specular]."""
    from scipy.spatial import cKDTree

    model = []
    for i, (r, g, b, spec) in enumerate(albedos):
        lo, hi = shade[i] if shade is not None else (prm.shade_lo, prm.shade_hi)
        ks = np.arange(lo, hi + 1e-6, 0.01)
        ss = np.arange(0.0, prm.spec_scale * spec + 1e-6, 0.02)
        c = np.array([r, g, b])
        model.append(np.minimum(255.0, 255.0 * (ks[:, None, None] * c + ss[None, :, None])).reshape(-1, 3))
    tree = cKDTree(np.unique(np.round(np.concatenate(model), 1), axis=0))
    n = 1 << _LUT_BITS
    step = 256 // n
    centres = (np.arange(n) * step + (step - 1) / 2.0).astype(np.float32)
    grid = np.stack(np.meshgrid(centres, centres, centres, indexing="ij"), -1).reshape(-1, 3)
    d, _ = tree.query(grid, k=1, distance_upper_bound=_LUT_MAX)
    return np.minimum(d, 255.0).astype(np.uint8)


class ColourSegmenter(Segmenter):
    """RGB-only segmentation from the catalogue's colours (it never reads the simulator's labels).

    1. **Table model.** Each catalogue background's base colour predicts a table colour; the one
       covering most of the image (≥ ``table_min_frac``) is refined to the median of the pixels near
       it (else the dominant colour of the lower image half is used — an unknown table top).
       Pixels within ``table_tol`` of it (per channel) are table.
    2. **Colour model.** Every other pixel p is fitted to each label's albedos c (the catalogue's
       part colours; robot, wiper, mug, floor and sky from the scene) under a shading model
       p ≈ min(255, 255·(k·c + s·[1,1,1])), k ∈ [shade_lo, shade_hi] (diffuse shading),
       s ∈ [0, spec_scale · specular] (white highlight); the distance to the nearest such colour
       is tabulated once per label in a 64³ colour LUT. The label with the smallest distance
       wins, unknown if it exceeds ``max_residual``. The candidate labels are the prompt
       (``labels=``) or the task's vocabulary, plus background.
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
        self._colours = _label_colours(task, cat, self.params.min_part_share)
        self._backgrounds = np.array([bg.rgba[:3] for bg in cat.backgrounds.values()], dtype=np.float32) * 255.0
        self.label_table = dict(enumerate(["background", "table", *self.vocabulary]))
        self._ids = {v: k for k, v in self.label_table.items()}
        self._objects = [lb for lb in self.vocabulary if lb not in ("robot", FIXTURES[task])]
        self._luts: dict[str, np.ndarray] = {}

    def warm(self) -> ColourSegmenter:
        """Build every label's colour LUT now (≈ 0.2–0.7 s each) instead of on first use."""
        for lb in ("background", *self.vocabulary):
            self._lut(lb)
        return self

    # -- model pieces
    def _lut(self, label: str) -> np.ndarray:
        if label not in self._luts:
            shade = BACKGROUND_SHADE if label == "background" else None
            self._luts[label] = _colour_lut(self._colours[label], self.params, shade)
        return self._luts[label]

    def table_colour(self, rgb: np.ndarray) -> np.ndarray:
        """(3,) float: the table colour of this image (step 1)."""
        px = rgb.reshape(-1, 3).astype(np.float32)
        tol = self.params.table_tol * 2.5
        best, best_frac = None, 0.0
        for base in self._backgrounds:
            # a flat, upward-facing table renders at about 0.97 × albedo under the scene's lights
            near = np.abs(px - 0.97 * base).max(1) <= tol
            frac = float(near.mean())
            if frac > best_frac:
                best, best_frac = near, frac
        if best is None or best_frac < self.params.table_min_frac:
            low = rgb[rgb.shape[0] // 2:].reshape(-1, 3)
            q = (low // 8).astype(np.int32)
            keys = q[:, 0] * 1024 + q[:, 1] * 32 + q[:, 2]
            mode = np.bincount(keys).argmax()
            best = np.zeros(len(px), dtype=bool)
            sel = keys == mode
            return np.median(low[sel].astype(np.float32), axis=0)
        return np.median(px[best], axis=0)

    def _residuals(self, px: np.ndarray, labels: Sequence[str]) -> np.ndarray:
        """(P, L) distance (RGB levels) of each pixel to each label's colour model (step 2)."""
        shift = 8 - _LUT_BITS
        q = px.astype(np.int32) >> shift
        key = (q[:, 0] << (2 * _LUT_BITS)) | (q[:, 1] << _LUT_BITS) | q[:, 2]
        return np.stack([self._lut(lb)[key] for lb in labels], axis=1).astype(np.float32)

    # -- the backend
    def label_ids(self, rgb: np.ndarray, labels: Iterable[str] | None = None) -> np.ndarray:
        """(H, W) uint8 ids in ``label_table`` (background and table included)."""
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[0] < 2 or rgb.shape[1] < 2:
            raise SegmentationError(f"expected an (H, W, 3) RGB image, got shape {rgb.shape}")
        rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
        h, w = rgb.shape[:2]
        prm = self.params
        wanted = None if labels is None else set(labels)
        want = [lb for lb in self.vocabulary if wanted is None or lb in wanted]
        cand = ("background", *want)
        cand_ids = np.array([self._ids[c] for c in cand], dtype=np.uint8)
        unknown = np.uint8(255)
        table_id = np.uint8(self._ids["table"])
        table = np.abs(rgb.astype(np.float32) - self.table_colour(rgb)).max(2) <= prm.table_tol
        lab = np.full((h, w), table_id, dtype=np.uint8)
        fg = np.flatnonzero(~table.ravel())
        if len(fg) == 0:
            return lab
        # step 2: per-pixel colour fit
        r = self._residuals(rgb.reshape(-1, 3)[fg], cand)  # (P, L)
        best = r.argmin(1)
        rbest = r[np.arange(len(fg)), best]
        known = rbest <= prm.max_residual
        compatible = (r <= rbest[:, None] + prm.ambiguity) & known[:, None]  # (P, L)
        seed = known & (compatible.sum(1) == 1)
        flat = lab.ravel()
        flat[fg] = np.where(known, cand_ids[best], unknown)
        # step 3a: an ambiguous pixel takes the compatible label with the most unambiguous pixels
        # ("seeds") around it (a (2·context+1)² window); resolved pixels seed the next round, up to
        # ``propagate`` rounds (region growing); still unresolved ones keep their best fit
        amb = known & ~seed
        if amb.any():
            k = 2 * prm.context + 1
            cur = np.where(seed, best, -1)  # per fg pixel: resolved candidate index, or -1
            todo = amb.copy()
            for _ in range(max(1, prm.propagate)):
                idx = np.flatnonzero(todo)
                votes = np.zeros((len(idx), len(cand)), dtype=np.float32)
                for j in range(len(cand)):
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
            flat[fg[amb]] = cand_ids[cur[amb]]
        lab = flat.reshape(h, w)
        # step 3b: robot / background regions enter from the image border
        second = np.full(h * w, unknown, dtype=np.uint8)
        if r.shape[1] > 1:
            r2 = r.copy()
            r2[np.arange(len(fg)), best] = np.inf
            b2 = r2.argmin(1)
            second[fg] = np.where(r2[np.arange(len(fg)), b2] <= prm.max_residual, cand_ids[b2], unknown)
        second = second.reshape(h, w)
        for name in prm.border_labels:
            if name not in cand:
                continue
            m = (lab == self._ids[name]).astype(np.uint8)
            if not m.any():
                continue
            n, comp2, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
            for k in range(1, n):
                x, y, bw, bh, area = stats[k]
                if not (x == 0 or y == 0 or x + bw == w or y + bh == h) and area < prm.min_border_area:
                    sel = comp2 == k
                    lab[sel] = second[sel]
        # step 3c: one object label per connected object region
        obj_ids = np.array([self._ids[o] for o in self._objects if o in want], dtype=np.uint8)
        if len(obj_ids) > 1:
            is_obj = np.isin(lab, obj_ids)
            if is_obj.any():
                n, comp3 = cv2.connectedComponents(is_obj.astype(np.uint8), connectivity=8)
                flat_c, flat_l = comp3[is_obj], lab[is_obj]
                counts = np.zeros((n, 256), dtype=np.int64)
                np.add.at(counts, (flat_c, flat_l), 1)
                lab[is_obj] = counts.argmax(1).astype(np.uint8)[flat_c]
        # step 3d: unknown pixels take their neighbours' majority label
        unk = lab == unknown
        if unk.any() and prm.fill_unknown > 0:
            lab = self._fill_unknown(lab, unk, int(unknown), prm.fill_unknown)
        lab[lab == unknown] = 0
        return lab

    def _fill_unknown(self, lab: np.ndarray, unk: np.ndarray, unknown_id: int, radius: int) -> np.ndarray:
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
