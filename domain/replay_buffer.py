"""The demonstration dataset: one zarr v3 replay buffer per task (the diffusion-policy layout).

``<data_dir>/<task>.zarr``:

=========================  =====================  ============================================
path                       shape, dtype           meaning
=========================  =====================  ============================================
``data/img_<cam>``         (N, H, W, 3) uint8     camera RGB, one row per control step
``data/seg_<cam>``         (N, H, W) uint8        camera semantic label ids (optional)
``data/state``             (N, 10) float32        proprioception (``aba_proto.spaces``)
``data/action``            (N, 10) float32        absolute TCP target taken from that observation
``meta/episode_ends``      (E,) int64             exclusive end row of each episode
=========================  =====================  ============================================

Root attributes: ``task``, ``image_size``, ``cameras``, ``labels`` ({"id": name}),
``control_hz``, ``seed``, ``requested``, ``failed`` and ``episodes`` (one {condition, object,
mode_or_category, seed, success, subgoals, steps} per episode, in row order).

:class:`ReplayBuffer` is the one class that writes (:meth:`ReplayBuffer.write`) and reads
(:meth:`ReplayBuffer.open`, lazily; :meth:`ReplayBuffer.load`, fully into memory and checked)
such a buffer. Writing goes to ``<path>.tmp`` and is renamed into place, so a reader never sees
a half-written buffer.
"""

from __future__ import annotations

import hashlib
import os
import shutil
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

#: every per-row array the sim's collection writes, in this order
ARRAYS = ("img_front", "img_wrist", "seg_front", "seg_wrist", "state", "action")


class DatasetError(ValueError):
    """The replay buffer is missing, malformed or inconsistent (message names the file)."""


def dataset_path(data_dir: str | Path, task: str) -> Path:
    """``<data_dir>/<task>.zarr``."""
    return Path(data_dir) / f"{task}.zarr"


@dataclass
class ReplayBuffer:
    """A replay buffer: ``data[name]`` are (N, …) arrays — zarr arrays read on access after
    :meth:`open`, numpy arrays after :meth:`load` — ``episode_ends`` (E,) int64 (exclusive)."""

    path: Path
    data: dict[str, Any]
    episode_ends: np.ndarray
    attrs: dict[str, Any]

    # ------------------------------------------------------------------ reading
    @classmethod
    def open(cls, path: str | Path) -> ReplayBuffer:
        """A lazy, read-only view of the buffer at ``path``."""
        import zarr

        path = Path(path)
        if not path.exists():
            raise DatasetError(f"{path}: dataset not found")
        try:
            root = zarr.open_group(str(path), mode="r")
        except Exception as exc:  # zarr raises several types for a non-group path
            raise DatasetError(f"{path}: not a zarr group ({exc})") from exc
        for key in ("meta/episode_ends", "data"):
            if key not in root:
                raise DatasetError(f"{path}: missing key '{key}'")
        ends = np.asarray(root["meta/episode_ends"][:], dtype=np.int64)
        group = root["data"]
        data = {k: group[k] for k in group.array_keys()}
        return cls(path, data, ends, dict(root.attrs))

    def load(self, cameras: tuple[str, ...] | None = None) -> ReplayBuffer:
        """The images of ``cameras`` (default: the buffer's), state and action in memory, checked
        for keys, dtypes, shapes and finite values.

        Raises:
            DatasetError: a missing key or inconsistent shapes (the message names both).
        """
        cams = tuple(cameras or self.cameras)
        keys = ("state", "action", *(f"img_{c}" for c in cams))
        missing = [k for k in keys if k not in self.data]
        if missing:
            raise DatasetError(f"{self.path}: missing key 'data/{missing[0]}'")
        data = {k: np.asarray(self.data[k][...]) for k in keys}
        data["state"] = data["state"].astype(np.float32)
        data["action"] = data["action"].astype(np.float32)
        loaded = ReplayBuffer(self.path, data, self.episode_ends, dict(self.attrs, cameras=list(cams)))
        loaded._check()
        return loaded

    def _check(self) -> None:
        state, action, ends, n = self.state, self.action, self.episode_ends, len(self.state)
        if state.ndim != 2 or action.ndim != 2 or action.shape[0] != n:
            raise DatasetError(f"{self.path}: data/state {state.shape} and data/action {action.shape} must be (N, dim)")
        for cam, img in self.images.items():
            if img.dtype != np.uint8 or img.ndim != 4 or img.shape[0] != n or img.shape[-1] != 3:
                raise DatasetError(f"{self.path}: data/img_{cam} must be ({n}, H, W, 3) uint8, got {img.shape} {img.dtype}")
        if ends.ndim != 1 or len(ends) == 0:
            raise DatasetError(f"{self.path}: meta/episode_ends must be a non-empty 1-D array")
        if np.any(np.diff(ends) <= 0) or ends[0] <= 0 or ends[-1] != n:
            raise DatasetError(f"{self.path}: meta/episode_ends must increase strictly and end at N={n}, got last={ends[-1]}")
        if not (np.isfinite(state).all() and np.isfinite(action).all()):
            raise DatasetError(f"{self.path}: data/state or data/action contains NaN or inf")

    # ------------------------------------------------------------------ writing
    @classmethod
    def write(cls, path: str | Path, episodes: Iterable[Mapping[str, np.ndarray]], attrs: Mapping[str, Any],
              rows_per_chunk_bytes: int = 2**20) -> ReplayBuffer:
        """Write ``episodes`` (each: array name → (T, …) array, the same names and trailing
        shapes in every episode) to ``path`` with root ``attrs``; returns the opened buffer."""
        import zarr

        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        root = zarr.open_group(str(tmp), mode="w", zarr_format=3)
        data = root.create_group("data")
        arrays: dict[str, Any] = {}
        ends: list[int] = []
        n = 0
        for ep in episodes:
            t = len(next(iter(ep.values())))
            for k, v in ep.items():
                v = np.asarray(v)
                if k not in arrays:
                    frame = max(1, int(np.prod(v.shape[1:])) * v.dtype.itemsize)
                    chunk = (max(1, min(256, rows_per_chunk_bytes // frame)), *v.shape[1:])
                    arrays[k] = data.create_array(k, shape=(0, *v.shape[1:]), dtype=v.dtype, chunks=chunk)
                arrays[k].resize((n + t, *v.shape[1:]))
                arrays[k][n:n + t] = v
            n += t
            ends.append(n)
        root.create_group("meta").create_array("episode_ends", data=np.asarray(ends, dtype=np.int64))
        root.attrs.update(dict(attrs))
        shutil.rmtree(path, ignore_errors=True)
        os.replace(tmp, path)
        return cls.open(path)

    # ------------------------------------------------------------------ views
    @property
    def task(self) -> str:
        return str(self.attrs.get("task", self.path.name.removesuffix(".zarr")))

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self.attrs.get("cameras") or ("front", "wrist"))

    @property
    def images(self) -> dict[str, Any]:
        """Camera → (N, H, W, 3) uint8 RGB."""
        return {c: self.data[f"img_{c}"] for c in self.cameras if f"img_{c}" in self.data}

    @property
    def state(self) -> Any:
        return self.data["state"]

    @property
    def action(self) -> Any:
        return self.data["action"]

    @property
    def labels(self) -> dict[int, str]:
        """Label id → semantic label of the ``seg_<cam>`` images."""
        return {int(k): v for k, v in self.attrs.get("labels", {}).items()}  # {} without segmentation

    @property
    def n_episodes(self) -> int:
        return len(self.episode_ends)

    @property
    def n_steps(self) -> int:
        return int(self.episode_ends[-1]) if len(self.episode_ends) else 0

    @property
    def image_size(self) -> tuple[int, int]:
        first = self.images[self.cameras[0]]
        return (int(first.shape[1]), int(first.shape[2]))

    @property
    def episode_starts(self) -> np.ndarray:
        return np.concatenate([[0], self.episode_ends[:-1]]).astype(np.int64)

    def episode_index(self) -> tuple[np.ndarray, np.ndarray]:
        """Per row: ``(episode id (N,) int64, step within the episode (N,) int64)``."""
        lengths = np.diff(np.concatenate([[0], self.episode_ends]))
        episode = np.repeat(np.arange(self.n_episodes), lengths)
        step = np.arange(self.n_steps) - np.repeat(self.episode_starts, lengths)
        return episode, step

    def object_labels(self) -> list[str]:
        """The semantic labels of the catalogue objects its episodes show (the ``object`` of each
        ``attrs["episodes"]`` entry), each once, in first-seen order; an object the default
        catalogue lacks is skipped."""
        from aba_domain.catalog import default_catalog

        cat = default_catalog()
        return list(dict.fromkeys(cat.objects[e["object"]].label for e in self.attrs.get("episodes", [])
                                  if e.get("object") in cat.objects))

    def episode_conditions(self) -> list[str]:
        """The condition of each episode (``attrs["episodes"]``, row order), (E,) names.

        Raises:
            DatasetError: the attributes do not list one entry with a condition per episode.
        """
        entries = self.attrs.get("episodes", [])
        names = [e.get("condition") if isinstance(e, Mapping) else None for e in entries]
        if len(names) != self.n_episodes or not all(isinstance(n, str) and n for n in names):
            raise DatasetError(f"{self.path}: attrs 'episodes' does not name a condition for each of its "
                               f"{self.n_episodes} episodes")
        return names

    def episode_slice(self, i: int) -> slice:
        start = int(self.episode_ends[i - 1]) if i > 0 else 0
        return slice(start, int(self.episode_ends[i]))

    def episode(self, i: int) -> dict[str, np.ndarray]:
        """All arrays of episode ``i`` as numpy arrays (T, …)."""
        sl = self.episode_slice(i)
        return {k: np.asarray(v[sl]) for k, v in self.data.items()}

    def fingerprint(self) -> str:
        """sha256 (hex, first 16 chars) over task, cameras, episode ends, state, action, images."""
        h = hashlib.sha256()
        h.update(repr((self.task, self.cameras)).encode())
        for arr in (self.episode_ends, self.state, self.action, *(self.images[c] for c in self.cameras)):
            arr = np.asarray(arr)
            h.update(repr((arr.dtype.str, arr.shape)).encode())
            h.update(np.ascontiguousarray(arr).data)
        return h.hexdigest()[:16]
