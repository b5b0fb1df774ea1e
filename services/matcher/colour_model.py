"""The colour model of the ``cv`` segmentation backend (steps 1 and 2 of
:class:`services.matcher.segmentation.ColourSegmenter`): what colour each label renders in.

* **Table.** Each catalogue background's base colour predicts a table colour; the one covering
  most of the image (≥ ``table_min_frac``) is refined to the median of the pixels near it (else
  the dominant colour of the lower image half is used — an unknown table top).
* **Labels.** Each label has albedos c (0…1 RGB + the material's specular; the catalogue's part
  colours of the task objects, the scene's own colours for robot, wiper, mug, floor and sky). A
  pixel p renders from c under the shading model p ≈ min(255, 255·(k·c + s·[1,1,1])),
  k ∈ [shade_lo, shade_hi] (diffuse shading), s ∈ [0, spec_scale · specular] (white highlight).
  The distance (RGB levels) from a pixel to the nearest such colour is tabulated once per label
  in a 64³ LUT (bins of 4 levels per channel), built on first use.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from aba_domain import palette
from aba_domain.catalog import FIXTURES, resolve_catalog

# colour models (0…1 RGB + the material's specular) of the scene parts that are not catalogue
# entries; the floor is lit, the (unlit) sky gradient has no highlights. Shading ranges (k) per
# background colour: the floor is lit, the sky is not.
ROBOT_RGB = ((*palette.ROBOT_RGB, palette.DEFAULT_SPECULAR),)
WIPER_RGB = ((*palette.WIPER_HANDLE_RGB, palette.DEFAULT_SPECULAR), (*palette.WIPER_BLADE_RGB, palette.DEFAULT_SPECULAR))
MUG_RGB = ((*palette.MUG_RGB, palette.DEFAULT_SPECULAR),)
BACKGROUND_RGB = ((*palette.FLOOR_RGB, 0.0), (*palette.SKY_RGB[0], 0.0), (*palette.SKY_RGB[1], 0.0),
                  (*palette.SKY_MID_RGB[0], 0.0), (*palette.SKY_MID_RGB[1], 0.0))
BACKGROUND_SHADE = ((0.6, 1.6), (0.85, 1.15), (0.85, 1.15), (0.85, 1.15), (0.85, 1.15))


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



class ColourModel:
    """The table model and the per-label colour LUTs of one task (see the module docstring)."""

    def __init__(self, task: str, catalog: Any = None, params: ColourParams | None = None) -> None:
        self.params = params or ColourParams()
        cat = resolve_catalog(catalog)
        self.colours = _label_colours(task, cat, self.params.min_part_share)
        self._backgrounds = np.array([bg.rgba[:3] for bg in cat.backgrounds.values()], dtype=np.float32) * 255.0
        self._luts: dict[str, np.ndarray] = {}

    def lut(self, label: str) -> np.ndarray:
        """(64³,) uint8 distance LUT of ``label`` (built on first use)."""
        if label not in self._luts:
            shade = BACKGROUND_SHADE if label == "background" else None
            self._luts[label] = _colour_lut(self.colours[label], self.params, shade)
        return self._luts[label]

    def table_colour(self, rgb: np.ndarray) -> np.ndarray:
        """(3,) float: the table colour of an (H, W, 3) uint8 image."""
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
            sel = keys == mode
            return np.median(low[sel].astype(np.float32), axis=0)
        return np.median(px[best], axis=0)

    def residuals(self, px: np.ndarray, labels: Sequence[str]) -> np.ndarray:
        """(P, 3) uint8 pixels → (P, L) float32 distance (RGB levels) to each label's colours."""
        shift = 8 - _LUT_BITS
        q = px.astype(np.int32) >> shift
        key = (q[:, 0] << (2 * _LUT_BITS)) | (q[:, 1] << _LUT_BITS) | q[:, 2]
        return np.stack([self.lut(lb)[key] for lb in labels], axis=1).astype(np.float32)


__all__ = ["BACKGROUND_RGB", "BACKGROUND_SHADE", "MUG_RGB", "ROBOT_RGB", "WIPER_RGB", "ColourModel", "ColourParams",
           "task_labels"]
