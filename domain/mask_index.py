"""The mask index's format: segmentation masks of every ID dataset row, stored packed.

For each camera, each mask label (the labels seen on the ID side: robot, the task fixture and the ID
objects) and each dataset row, the mask is stored as packed bits (``np.packbits`` over the H·W
pixels, row-major): ``bits[cam]`` is ``(N, L, ceil(H·W / 8))`` uint8 — 1 152 bytes per 96×96 mask,
8× smaller than bool. Alongside: ``area`` ``(N, C, L)`` pixel counts and ``bbox`` ``(N, C, L, 4)``
int16 ``(x_min, y_min, x_max, y_max)`` inclusive (``-1`` when empty), so edge strips are cut
without unpacking.

``MaskIndex.save`` / ``load_index`` use one ``.npz`` file (compressed) with a JSON ``meta`` that
names the dataset (path, rows, episode-ends digest), the backend and the labels; ``load_index``
refuses a file made from another dataset when ``expect`` is given. The matcher builds indexes
(``services.matcher.index``).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from aba_domain.catalog import NON_MASK_LABELS
from aba_domain.npz import load_npz, save_npz

INDEX_VERSION = 1

#: the colours an ID row's masks are drawn in for a person (label ``i`` of an index in
#: ``mask_colour(i)``; row 0 is the background): the expert's retrieved ID frames
MASK_COLOURS = np.array([[0, 0, 0], [230, 90, 60], [90, 200, 90], [80, 140, 240], [240, 210, 70], [200, 90, 220]],
                        dtype=np.uint8)


def mask_colour(label_index: int) -> np.ndarray:
    """(3,) uint8 RGB of the index's label ``label_index`` (colours repeat after five labels)."""
    return MASK_COLOURS[1 + label_index % (len(MASK_COLOURS) - 1)]


def index_labels(path: str | Path) -> list[str]:
    """The labels of an index file, in index order, from its meta alone (the masks are not read)."""
    import json

    try:
        with np.load(Path(path), allow_pickle=False) as f:
            return list(json.loads(str(f["meta"]))["labels"])
    except Exception as exc:  # missing, damaged, not an index
        raise MaskIndexError(f"{path}: no mask index labels ({type(exc).__name__}: {exc})") from None


class MaskIndexError(ValueError):
    """A mask index is missing, malformed or belongs to another dataset."""


def episode_digest(episode_ends: np.ndarray) -> str:
    return hashlib.sha256(np.asarray(episode_ends, dtype=np.int64).tobytes()).hexdigest()[:16]


def bbox_of(masks: np.ndarray) -> np.ndarray:
    """(..., H, W) bool → (..., 4) int16 (x_min, y_min, x_max, y_max), -1 where empty."""
    cols = masks.any(-2)  # (..., W)
    rows = masks.any(-1)  # (..., H)
    w, h = cols.shape[-1], rows.shape[-1]
    nonempty = cols.any(-1)
    x0 = np.argmax(cols, -1)
    x1 = w - 1 - np.argmax(cols[..., ::-1], -1)
    y0 = np.argmax(rows, -1)
    y1 = h - 1 - np.argmax(rows[..., ::-1], -1)
    out = np.stack([x0, y0, x1, y1], -1).astype(np.int16)
    out[~nonempty] = -1
    return out


@dataclass
class MaskIndex:
    """Packed ID masks; see the module docstring."""

    labels: list[str]
    cameras: list[str]
    shape: tuple[int, int]
    bits: dict[str, np.ndarray]  # cam → (N, L, nbytes) uint8
    area: np.ndarray  # (N, C, L) int32
    bbox: np.ndarray  # (N, C, L, 4) int16
    meta: dict[str, Any]

    def __len__(self) -> int:
        return int(self.area.shape[0])

    @property
    def nbytes_per_mask(self) -> int:
        return int(next(iter(self.bits.values())).shape[2])

    def label_index(self, label: str) -> int:
        try:
            return self.labels.index(label)
        except ValueError:
            raise KeyError(f"label {label!r} is not on the ID side; ID labels: {', '.join(self.labels)}") from None

    def packed(self, rows: np.ndarray, cam: str, label: str) -> np.ndarray:
        """(B, nbytes) packed masks of ``rows``."""
        return self.bits[cam][np.asarray(rows), self.label_index(label)]

    def masks(self, rows: np.ndarray | list[int], cam: str, label: str) -> np.ndarray:
        """(B, H, W) bool masks of ``rows`` (unpacked)."""
        h, w = self.shape
        p = self.packed(np.asarray(rows), cam, label)
        return np.unpackbits(p, axis=1, count=h * w).reshape(-1, h, w).astype(bool)

    def frame_masks(self, row: int, cam: str) -> dict[str, np.ndarray]:
        """label → (H, W) bool mask of one row's camera, for the labels present in it."""
        h, w = self.shape
        bits = np.unpackbits(self.bits[cam][int(row)], axis=1, count=h * w).reshape(-1, h, w).astype(bool)
        return {lb: bits[i] for i, lb in enumerate(self.labels) if self.area[int(row), self.cameras.index(cam), i] > 0}

    @property
    def memory_bytes(self) -> int:
        return int(sum(b.nbytes for b in self.bits.values()) + self.area.nbytes + self.bbox.nbytes)

    def save(self, path: str | Path) -> Path:
        arrays = {"area": self.area, "bbox": self.bbox, **{f"bits_{c}": b for c, b in self.bits.items()}}
        meta = dict(self.meta, labels=self.labels, cameras=self.cameras, shape=list(self.shape),
                    version=INDEX_VERSION)
        return save_npz(path, arrays, meta)


def load_index(path: str | Path, expect: dict[str, Any] | None = None) -> MaskIndex:
    """Read an index; ``expect`` (e.g. ``{"rows": N, "episodes_digest": d}``) must match its meta."""
    path, arrays, meta = load_npz(path, "mask index", MaskIndexError, ("area", "bbox"),
                                  mapped=("bits_*",))
    try:
        bits = {c: arrays[f"bits_{c}"] for c in meta["cameras"]}
    except KeyError as exc:
        raise MaskIndexError(f"{path}: unreadable mask index (no masks for camera {exc})") from None
    area, bbox = arrays["area"], arrays["bbox"]
    if meta.get("version") != INDEX_VERSION:
        raise MaskIndexError(f"{path}: index version {meta.get('version')} != {INDEX_VERSION}")
    for k, v in (expect or {}).items():
        if meta.get(k) != v:
            raise MaskIndexError(f"{path}: made for another dataset ({k} {meta.get(k)!r} != {v!r})")
    return MaskIndex(list(meta["labels"]), list(meta["cameras"]), tuple(meta["shape"]), bits, area, bbox, meta)


def index_from_label_images(label_images: dict[str, np.ndarray], label_table: dict[int, str],
                            labels: list[str] | None = None, meta: dict[str, Any] | None = None) -> MaskIndex:
    """Build an index from (N, H, W) label-id images per camera (e.g. tests, synthetic data)."""
    cams = list(label_images)
    n, h, w = next(iter(label_images.values())).shape
    if labels is None:
        present = set()
        for ids in label_images.values():
            present |= {int(i) for i in np.unique(ids)}
        labels = [label_table[i] for i in sorted(present) if i in label_table and label_table[i] not in NON_MASK_LABELS]
    ids_of = {v: k for k, v in label_table.items()}
    nbytes = (h * w + 7) // 8
    bits = {c: np.zeros((n, len(labels), nbytes), dtype=np.uint8) for c in cams}
    area = np.zeros((n, len(cams), len(labels)), dtype=np.int32)
    bbox = np.full((n, len(cams), len(labels), 4), -1, dtype=np.int16)
    for ci, c in enumerate(cams):
        ids = np.asarray(label_images[c])
        for li, lb in enumerate(labels):
            m = ids == ids_of[lb]
            bits[c][:, li] = np.packbits(m.reshape(n, -1), axis=1)
            area[:, ci, li] = m.reshape(n, -1).sum(1)
            bbox[:, ci, li] = bbox_of(m)
    return MaskIndex(list(labels), cams, (int(h), int(w)), bits, area, bbox, dict(meta or {}, rows=int(n)))
