"""The ``.npz`` artefacts beside a checkpoint (embedding bank, plan bank, mask indexes): arrays
plus a JSON ``meta``, written atomically (a temporary file renamed into place) and read with a
clear error that names the file.

Large arrays can be read *mapped* (``load_npz(..., mapped=("bits_*",))``): the first
reader writes an uncompressed ``.npy`` copy to a cache folder keyed by the artefact's SHA-256
(``$ABA_CACHE/mapped/<digest>/``, default ``~/.cache/aba``), and every reader maps that copy
read-only. The processes on one host that read the same artefact (the matcher workers) then
share its pages instead of each holding its own decompressed copy. Where the cache cannot be
written, the arrays are read into memory as before.
"""

from __future__ import annotations

import contextlib
import fnmatch
import hashlib
import json
import logging
import os
import uuid
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from aba_runtime.cache import cache_root

log = logging.getLogger(__name__)


def save_npz(path: str | Path, arrays: dict[str, np.ndarray], meta: dict[str, Any], compress: bool = True) -> Path:
    """Write ``arrays`` and ``meta`` (as the JSON string array ``meta``) to ``path`` atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    (np.savez_compressed if compress else np.savez)(tmp, meta=np.array(json.dumps(meta)), **arrays)
    os.replace(tmp, path)
    return path


def load_npz(path: str | Path, what: str, error: type[Exception], required: tuple[str, ...] = (),
             default_name: str | None = None, hint: str = "",
             mapped: Sequence[str] = ()) -> tuple[Path, dict[str, np.ndarray], dict[str, Any]]:
    """(resolved path, arrays, meta) of an artefact. ``path`` may be the checkpoint folder when
    ``default_name`` is given. A missing file, a missing ``required`` array or an unreadable file
    raises ``error`` naming the file and ``what`` it should be (``hint``: how to make it). The
    arrays whose names match a pattern in ``mapped`` (``fnmatch``, e.g. ``"bits_*"``) come back as read-only maps of a shared cached copy where the cache
    can be written (see the module docstring)."""
    path = Path(path)
    if default_name is not None and path.is_dir():
        path = path / default_name
    if not path.is_file():
        raise error(f"{path}: {what} not found{hint}")
    try:
        with np.load(path, allow_pickle=False) as f:
            missing = [k for k in ("meta", *required) if k not in f.files]
            if missing:
                raise error(f"{path}: missing array(s) {missing}")
            share = [k for k in f.files if any(fnmatch.fnmatchcase(k, pattern) for pattern in mapped)]
            cache = _mapped_dir(path) if share else None
            maps = {k: m for k in share if cache is not None and (m := _open_map(cache / f"{k}.npy")) is not None}
            arrays = {k: f[k] for k in f.files if k not in maps}
    except error:
        raise
    except Exception as exc:  # zipfile / ValueError on a damaged file
        raise error(f"{path}: unreadable {what} ({exc})") from exc
    try:
        meta = json.loads(str(arrays.pop("meta")))
    except ValueError as exc:
        raise error(f"{path}: unreadable {what} metadata ({exc})") from exc
    if cache is not None:
        for k in share:
            if k not in maps and (m := _write_map(cache / f"{k}.npy", arrays[k])) is not None:
                arrays[k] = m  # the decompressed copy is dropped: the map's pages are shared
    arrays.update(maps)
    return path, arrays, meta


def _mapped_dir(path: Path) -> Path | None:
    """``<cache>/mapped/<sha256 of the artefact, 24 hex>/``, made if need be; None where it cannot be."""
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    folder = cache_root() / "mapped" / h.hexdigest()[:24]
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        log.warning("cannot make the shared array cache %s (%s): reading %s into memory", folder, exc, path)
        return None
    return folder


def _open_map(npy: Path) -> np.ndarray | None:
    """A read-only map of a cached copy; None when it is absent or damaged (then it is written again)."""
    if not npy.is_file():
        return None
    try:
        return np.load(npy, mmap_mode="r", allow_pickle=False)
    except (OSError, ValueError) as exc:
        log.warning("damaged cached copy %s (%s): writing it again", npy, exc)
        return None


def _write_map(npy: Path, array: np.ndarray) -> np.ndarray | None:
    """Write ``array`` uncompressed to ``npy`` atomically (readers racing to write it all win) and map it."""
    tmp = npy.with_name(f".{npy.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with tmp.open("wb") as f:
            np.save(f, np.ascontiguousarray(array), allow_pickle=False)
        os.replace(tmp, npy)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        log.warning("cannot write the shared copy %s (%s): keeping the array in memory", npy, exc)
        return None
    return _open_map(npy)
