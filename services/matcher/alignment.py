"""Step 2 of a match: functional alignment of the OOD segments with each candidate's ID segments.

For a feature (X, Y, kind) the OOD mask ω̂ of label X and each candidate's ID mask ω of label Y
are reduced to a region R_kind and compared by IoU(R(ω), R(ω̂)) = |∩| / |∪| (0 when both are
empty). With the segment's pixel extent x_min…x_max, y_min…y_max (image axes, y down) and the
band width b pixels (``MatcherConfig.edge_band`` · image width, default 1/16 → 6 px at 96 px):

======= =====================================================
kind    region of the segment ω
======= =====================================================
overlap ω itself
left    {(x, y) ∈ ω : x < x_min + b}
right   {(x, y) ∈ ω : x > x_max − b}
top     {(x, y) ∈ ω : y < y_min + b}
base    {(x, y) ∈ ω : y > y_max − b}
======= =====================================================

f = Σ_features Σ_cameras w_cam · IoU, summed over both cameras by default (``camera_weights``;
a weight 0 drops a camera). All candidates are scored at once on packed bits (bitwise AND +
popcount over the ``(B, H·W/8)`` candidate axis); the regions are cut with precomputed
column/row band masks, no unpacking.

Ranking (:func:`rank`): by f, descending; ties (e.g. "pass", which has no features, or all-zero
f) by the proprioceptive distance, ascending. The first ``top_m`` are O_f.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from aba_domain.mask_index import MaskIndex, bbox_of
from aba_proto.language import KINDS, Correspondence

from .errors import MatcherError
from .segmentation import SegmentMap

_POP = np.array([bin(i).count("1") for i in range(256)], dtype=np.uint8)


def popcount(bits: np.ndarray) -> np.ndarray:
    """Set bits along the last axis of a uint8 array."""
    if hasattr(np, "bitwise_count"):
        return np.bitwise_count(bits).sum(-1, dtype=np.int64)
    return _POP[bits].sum(-1, dtype=np.int64)


class BandMasks:
    """Packed masks of pixel bands, one per start coordinate: ``left[x0]`` = {x < x0 + b},
    ``right[x1]`` = {x > x1 − b}, ``top[y0]`` = {y < y0 + b}, ``base[y1]`` = {y > y1 − b}; index
    ``W`` / ``H`` (for an empty segment, bbox −1) is the empty band."""

    def __init__(self, shape: tuple[int, int], band: int) -> None:
        h, w = shape
        self.shape, self.band = (h, w), int(band)
        ys, xs = np.mgrid[0:h, 0:w]
        b = self.band

        def pack(m: np.ndarray) -> np.ndarray:
            return np.packbits(m.reshape(m.shape[0], -1), axis=1)

        cx = np.arange(w)[:, None, None]
        cy = np.arange(h)[:, None, None]
        empty = np.zeros((1, h, w), dtype=bool)
        self.left = pack(np.concatenate([xs[None] < cx + b, empty]))
        self.right = pack(np.concatenate([xs[None] > cx - b, empty]))
        self.top = pack(np.concatenate([ys[None] < cy + b, empty]))
        self.base = pack(np.concatenate([ys[None] > cy - b, empty]))

    def region(self, bits: np.ndarray, bbox: np.ndarray, kind: str) -> np.ndarray:
        """Packed region ``kind`` of packed masks ``bits`` (B, nbytes) with bboxes (B, 4)."""
        if kind == "overlap":
            return bits
        h, w = self.shape
        bbox = np.asarray(bbox)
        empty = bbox[:, 0] < 0
        if kind == "left":
            idx, table, n = bbox[:, 0], self.left, w
        elif kind == "right":
            idx, table, n = bbox[:, 2], self.right, w
        elif kind == "top":
            idx, table, n = bbox[:, 1], self.top, h
        elif kind == "base":
            idx, table, n = bbox[:, 3], self.base, h
        else:
            raise MatcherError(f"unknown feature kind {kind!r}; valid: {', '.join(KINDS)}")
        return bits & table[np.where(empty, n, idx).astype(np.int64)]


def iou_packed(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of packed masks along the last axis (broadcasting); 0 where both are empty."""
    inter = popcount(a & b)
    union = popcount(a | b)
    return np.where(union > 0, inter / np.maximum(union, 1), 0.0)


def region_mask(mask: np.ndarray, kind: str, band: int) -> np.ndarray:
    """Unpacked reference of a region (module docstring table): (H, W) bool → (H, W) bool."""
    m = np.asarray(mask, dtype=bool)
    if kind == "overlap" or not m.any():
        return m.copy()
    ys, xs = np.nonzero(m)
    yy, xx = np.mgrid[0:m.shape[0], 0:m.shape[1]]
    sel = {"left": xx < xs.min() + band, "right": xx > xs.max() - band,
           "top": yy < ys.min() + band, "base": yy > ys.max() - band}[kind]
    return m & sel


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two bool masks (0 when both are empty)."""
    a, b = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    u = int((a | b).sum())
    return int((a & b).sum()) / u if u else 0.0


@dataclass(frozen=True)
class QueryMasks:
    """The OOD side of one query, packed like the index: per camera, label → (bits, bbox)."""

    bits: dict[str, dict[str, np.ndarray]]
    bbox: dict[str, dict[str, np.ndarray]]

    @classmethod
    def from_segments(cls, segments: Mapping[str, SegmentMap]) -> QueryMasks:
        bits: dict[str, dict[str, np.ndarray]] = {}
        boxes: dict[str, dict[str, np.ndarray]] = {}
        for cam, sm in segments.items():
            bits[cam], boxes[cam] = {}, {}
            for lb, m in sm.masks.items():
                m = np.asarray(m, dtype=bool)
                bits[cam][lb] = np.packbits(m.reshape(-1))
                boxes[cam][lb] = bbox_of(m)
        return cls(bits, boxes)

    def get(self, cam: str, label: str, nbytes: int) -> tuple[np.ndarray, np.ndarray]:
        b = self.bits.get(cam, {}).get(label)
        if b is None:
            return np.zeros(nbytes, dtype=np.uint8), np.full(4, -1, dtype=np.int16)
        return b, self.bbox[cam][label]


def alignment_scores(index: MaskIndex, rows: np.ndarray, query: QueryMasks, correspondence: Correspondence,
                     bands: BandMasks, camera_weights: Mapping[str, float] | None = None,
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(f (B,), per-feature IoU summed over cameras (B, J)) for candidate ``rows``."""
    rows = np.asarray(rows, dtype=np.int64)
    feats = correspondence.features
    per = np.zeros((len(rows), len(feats)), dtype=np.float64)
    weights = {c: 1.0 for c in index.cameras} if camera_weights is None else dict(camera_weights)
    for j, feat in enumerate(feats):
        li = index.label_index(feat.id_label)
        for ci, cam in enumerate(index.cameras):
            wc = float(weights.get(cam, 0.0))
            if wc == 0.0:
                continue
            id_bits = index.bits[cam][rows, li]
            id_box = index.bbox[rows, ci, li]
            q_bits, q_box = query.get(cam, feat.ood_label, index.nbytes_per_mask)
            a = bands.region(id_bits, id_box, feat.kind)
            b = bands.region(q_bits[None, :], q_box[None, :], feat.kind)
            per[:, j] += wc * iou_packed(a, b)
    return per.sum(1), per


def rank(scores: np.ndarray, tiebreak: np.ndarray) -> np.ndarray:
    """Order: scores descending, then ``tiebreak`` ascending (stable)."""
    return np.lexsort((np.asarray(tiebreak), -np.round(np.asarray(scores, dtype=np.float64), 9)))


__all__ = [
    "BandMasks",
    "QueryMasks",
    "alignment_scores",
    "iou",
    "iou_packed",
    "popcount",
    "rank",
    "region_mask",
]
