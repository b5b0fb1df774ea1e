"""The ``.npz`` artefacts beside a checkpoint (embedding bank, plan bank, mask indexes): arrays
plus a JSON ``meta``, written atomically (a temporary file renamed into place) and read with a
clear error that names the file."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np


def save_npz(path: str | Path, arrays: dict[str, np.ndarray], meta: dict[str, Any], compress: bool = True) -> Path:
    """Write ``arrays`` and ``meta`` (as the JSON string array ``meta``) to ``path`` atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    (np.savez_compressed if compress else np.savez)(tmp, meta=np.array(json.dumps(meta)), **arrays)
    os.replace(tmp, path)
    return path


def load_npz(path: str | Path, what: str, error: type[Exception], required: tuple[str, ...] = (),
             default_name: str | None = None, hint: str = "") -> tuple[Path, dict[str, np.ndarray], dict[str, Any]]:
    """(resolved path, arrays, meta) of an artefact. ``path`` may be the checkpoint folder when
    ``default_name`` is given. A missing file, a missing ``required`` array or an unreadable file
    raises ``error`` naming the file and ``what`` it should be (``hint``: how to make it)."""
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
            arrays = {k: f[k] for k in f.files}
    except error:
        raise
    except Exception as exc:  # zipfile / ValueError on a damaged file
        raise error(f"{path}: unreadable {what} ({exc})") from exc
    try:
        meta = json.loads(str(arrays.pop("meta")))
    except ValueError as exc:
        raise error(f"{path}: unreadable {what} metadata ({exc})") from exc
    return path, arrays, meta
