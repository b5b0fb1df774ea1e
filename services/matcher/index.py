"""Builds the ID side's mask index (:mod:`aba_domain.mask_index`): every row of a replay buffer
segmented once with a backend (``sim`` or ``cv``) and packed.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from aba_domain.catalog import FIXTURES
from aba_domain.mask_index import MaskIndex, MaskIndexError, bbox_of, episode_digest, load_index
from aba_domain.replay_buffer import ReplayBuffer

from .segmentation import Segmenter, make_segmenter

log = logging.getLogger(__name__)


def build_index(dataset: str | Path, backend: str = "sim", segmenter: Segmenter | None = None,
                chunk: int = 1024, out: str | Path | None = None) -> MaskIndex:
    """Segment every row of a replay buffer once (``backend`` ``sim`` or ``cv``) and pack the masks.

    The labels indexed are robot, the task fixture and the task's ID objects (the conditions'
    objects in the buffer). ``out``: also save to that ``.npz`` path.
    """
    t0 = time.perf_counter()
    buf = ReplayBuffer.open(dataset)
    task = str(buf.attrs["task"])
    table = buf.labels
    labels = ["robot", FIXTURES[task], *buf.object_labels()]
    seg = segmenter or make_segmenter(backend, task=task, label_table=table)
    seg_ids = {v: k for k, v in seg.label_table.items()}
    cams = list(buf.attrs.get("cameras", ["front", "wrist"]))
    n = buf.n_steps
    h, w = (int(x) for x in buf.data[f"img_{cams[0]}"].shape[1:3])
    nbytes = (h * w + 7) // 8
    bits = {c: np.zeros((n, len(labels), nbytes), dtype=np.uint8) for c in cams}
    area = np.zeros((n, len(cams), len(labels)), dtype=np.int32)
    bbox = np.full((n, len(cams), len(labels), 4), -1, dtype=np.int16)
    for lo in range(0, n, chunk):
        hi = min(n, lo + chunk)
        for ci, c in enumerate(cams):
            segs = np.asarray(buf.data[f"seg_{c}"][lo:hi]) if seg.name == "sim" else None
            rgbs = np.asarray(buf.data[f"img_{c}"][lo:hi]) if seg.name != "sim" else None
            ids = seg.segment_batch(rgbs if rgbs is not None else np.zeros((hi - lo, h, w, 3), np.uint8), segs,
                                    labels)
            for li, lb in enumerate(labels):
                m = ids == seg_ids[lb]
                bits[c][lo:hi, li] = np.packbits(m.reshape(hi - lo, -1), axis=1)
                area[lo:hi, ci, li] = m.reshape(hi - lo, -1).sum(1)
                bbox[lo:hi, ci, li] = bbox_of(m)
    meta = {"task": task, "dataset": str(Path(dataset)), "rows": int(n), "episodes": int(buf.n_episodes),
            "episodes_digest": episode_digest(buf.episode_ends), "backend": seg.name,
            "build_s": round(time.perf_counter() - t0, 2)}
    index = MaskIndex(labels, cams, (h, w), bits, area, bbox, meta)
    log.info("indexed %s: %d rows × %d cameras × %d labels (%s backend) in %.1f s, %.1f MB", dataset, n,
             len(cams), len(labels), seg.name, meta["build_s"], index.memory_bytes / 1e6)
    if out is not None:
        index.save(out)
    return index


def load_or_build_index(dataset: str | Path, cache: str | Path | None = None, backend: str = "sim") -> MaskIndex:
    """The index of ``dataset`` from ``cache`` (default ``<dataset>.<backend>-masks.npz`` next to it)
    when it matches the dataset, else built (and written there)."""
    dataset = Path(dataset)
    cache = Path(cache) if cache is not None else dataset.with_name(f"{dataset.name}.{backend}-masks.npz")
    buf = ReplayBuffer.open(dataset)
    expect = {"rows": int(buf.n_steps), "episodes_digest": episode_digest(buf.episode_ends), "backend": backend}
    if cache.is_file():
        try:
            return load_index(cache, expect)
        except MaskIndexError as exc:
            log.warning("rebuilding the mask index: %s", exc)
    return build_index(dataset, backend, out=cache)
