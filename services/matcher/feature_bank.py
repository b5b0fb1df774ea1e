"""The DINOEmbed ID feature bank: the frozen features (``services.matcher.features``) of every row
of a task's replay buffer, built once and cached next to the dataset.

``build_feature_bank`` runs an extractor over every row of a replay buffer (``data/img_<cam>``,
cameras sorted) in chunks and returns ``(N, P, D)`` float16 in dataset order.
``load_or_build_feature_bank`` caches it as ``<dataset>.<slug(backbone)>-features.npz`` next to the
dataset (uncompressed, with a JSON meta: rows, episode-ends digest, cameras, the extractor's name
and configuration, weights sha256) and rebuilds it when any of those differ.
``ensure_feature_banks`` builds the banks before the matcher workers start.
"""

from __future__ import annotations

import json
import logging
import os
import re
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from aba_domain.mask_index import episode_digest
from aba_domain.replay_buffer import ReplayBuffer

from .features import FeatureError, FeatureExtractor, make_extractor

log = logging.getLogger(__name__)

FEATURES_VERSION = 1


def slug(text: str) -> str:
    """``"dinov2:vit_small_patch14_dinov2"`` → ``"dinov2-vit-small-patch14-dinov2"``."""
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")


def dataset_cameras(buf: Any) -> list[str]:
    """The cameras of a replay buffer (``data/img_<cam>`` arrays), sorted."""
    return sorted(k[len("img_"):] for k in buf.data if k.startswith("img_"))


def _expect(buf: Any, extractor: FeatureExtractor) -> dict[str, Any]:
    cams = dataset_cameras(buf)
    return {"version": FEATURES_VERSION, "rows": int(buf.n_steps), "episodes_digest": episode_digest(buf.episode_ends),
            "cameras": cams, "shape": [len(cams) * extractor.tokens_per_camera, extractor.dim], **extractor.config}


def _progress(enabled: bool, description: str, total: int) -> Any:
    if not enabled:
        return None
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    p = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                 TextColumn("{task.fields[rate]} rows/s"),
                 TimeElapsedColumn(), TimeRemainingColumn())
    p.start()
    p.add_task(description, total=total, rate="  -")
    return p


def build_feature_bank(dataset: str | Path, extractor: FeatureExtractor, out: Path | str | None = None,
                       batch_size: int = 64, progress: bool = True) -> np.ndarray:
    """Features of every row of a replay buffer, in dataset order: ``(N, P, D)`` float16.

    Reads ``data/img_<cam>`` in chunks of ``batch_size`` rows; ``out``: also save there (``.npz``,
    see ``save_feature_bank``); ``progress``: a rich progress bar.
    """
    t0 = time.perf_counter()
    dataset = Path(dataset)
    buf = ReplayBuffer.open(dataset)
    cams = dataset_cameras(buf)
    if not cams:
        raise FeatureError(f"{dataset}: no data/img_<camera> arrays")
    n = buf.n_steps
    bank = np.empty((n, len(cams) * extractor.tokens_per_camera, extractor.dim), dtype=np.float16)
    bar = _progress(progress, f"features {dataset.name}", n)
    try:
        for lo in range(0, n, max(1, int(batch_size))):
            hi = min(n, lo + max(1, int(batch_size)))
            bank[lo:hi] = extractor({c: np.asarray(buf.data[f"img_{c}"][lo:hi]) for c in cams})
            if bar is not None:
                rate = hi / max(time.perf_counter() - t0, 1e-9)
                bar.update(bar.task_ids[0], completed=hi, rate=f"{rate:5.0f}")
    finally:
        if bar is not None:
            bar.stop()
    build_s = time.perf_counter() - t0
    log.info("features of %s: %d rows → %s float16 (%.1f MB) with %s in %.1f s (%.0f rows/s)", dataset, n,
             bank.shape, bank.nbytes / 1e6, extractor.name, build_s, n / max(build_s, 1e-9))
    if out is not None:
        meta = dict(_expect(buf, extractor), dataset=str(dataset), build_s=round(build_s, 2))
        save_feature_bank(out, bank, meta)
    return bank


def save_feature_bank(path: Path | str, bank: np.ndarray, meta: dict[str, Any]) -> Path:
    """Write ``bank`` and its JSON ``meta`` to one uncompressed ``.npz`` (atomically)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            np.savez(f, features=np.asarray(bank, dtype=np.float16), meta=np.array(json.dumps(meta)))
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def load_feature_bank(path: Path | str, expect: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
    """``(features, meta)`` of a saved bank; ``FeatureError`` if it is missing, unreadable, or any key of
    ``expect`` differs from its meta."""
    path = Path(path)
    if not path.is_file():
        raise FeatureError(f"{path}: feature bank not found")
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            feats = z["features"]
    except Exception as exc:
        raise FeatureError(f"{path}: unreadable feature bank ({exc})") from exc
    for k, v in (expect or {}).items():
        if meta.get(k) != v:
            raise FeatureError(f"{path}: made for something else ({k} {meta.get(k)!r} != {v!r})")
    if list(feats.shape[1:]) != list(meta.get("shape", feats.shape[1:])) or len(feats) != meta.get("rows", len(feats)):
        raise FeatureError(f"{path}: features {feats.shape} disagree with the meta")
    return feats, meta


def default_cache_path(dataset: str | Path, extractor: FeatureExtractor) -> Path:
    dataset = Path(dataset)
    return dataset.with_name(f"{dataset.name}.{slug(extractor.backbone)}-features.npz")


def load_or_build_feature_bank(dataset: str | Path, extractor: FeatureExtractor, cache: Path | str | None = None,
                               progress: bool = True) -> np.ndarray:
    """The ID feature bank of ``dataset`` from ``cache`` (default ``<dataset>.<slug(backbone)>-features.npz``
    next to it) when its meta matches the dataset (rows, episode-ends digest, cameras) and the
    extractor (name, configuration, weights), else built and written there."""
    dataset = Path(dataset)
    cache = Path(cache) if cache is not None else default_cache_path(dataset, extractor)
    expect = _expect(ReplayBuffer.open(dataset), extractor)
    if cache.is_file():
        try:
            return load_feature_bank(cache, expect)[0]
        except FeatureError as exc:
            log.warning("rebuilding the feature bank: %s", exc)
    return build_feature_bank(dataset, extractor, out=cache, progress=progress)


def ensure_feature_banks(tasks: Sequence[str], data: Path | str = Path("data"), backbone: str = "efficientnet-lite0",
                         weights: Path | str | None = None, progress: bool = True) -> dict[str, Path]:
    """Build (or check) the DINOEmbed ID feature bank of each task's dataset once, before any
    matcher worker needs it: a worker builds it lazily on its first dino-embed request, which
    holds that single-threaded worker for minutes (every request behind it times out) and, with
    several workers, builds it once per worker. Returns task → cache path. Raises ``FeatureError``
    when a dataset is missing (run ``aba collect``)."""
    extractor = make_extractor(backbone, weights)
    out = {}
    for task in tasks:
        dataset = Path(data) / f"{task}.zarr"
        if not dataset.exists():
            raise FeatureError(f"dino-embed needs the dataset {dataset} to compute ID features (run `aba collect "
                               f"--task {task}`)")
        load_or_build_feature_bank(dataset, extractor, progress=progress)
        out[task] = default_cache_path(dataset, extractor)
    return out


__all__ = [
    "build_feature_bank",
    "dataset_cameras",
    "default_cache_path",
    "ensure_feature_banks",
    "load_feature_bank",
    "load_or_build_feature_bank",
    "save_feature_bank",
    "slug",
]
