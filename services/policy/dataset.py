"""In-memory replay buffer (zarr v3) and the diffusion_policy sequence sampler.

Layout of ``<data_dir>/<task>.zarr``::

    data/img_<cam>     (N, H, W, 3) uint8     one per camera in attrs["cameras"]
    data/state         (N, 10) float32        proprioception (aba_proto.spaces)
    data/action        (N, 10) float32        absolute TCP targets
    meta/episode_ends  (E,) int64             exclusive end index of each episode
    attrs: task, image_size, cameras, episodes

Sampling (To = obs_horizon, Tp = pred_horizon, Ta = action_horizon): a sample is anchored at the
current step ``t`` of an episode of length L; observations ``t-To+1 .. t`` (indices before the
episode start repeat the first frame) and actions ``t-To+1 .. t-To+Tp`` (indices past the end
repeat the last action). ``t`` ranges over ``0 .. max(0, L - Tp + Ta - 1 + To - 1)``, i.e. the
diffusion_policy convention with pad_before = To-1, pad_after = Ta-1.
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .config import PolicyConfig

log = logging.getLogger(__name__)


class DatasetError(ValueError):
    """The replay buffer is missing, malformed or inconsistent (message names the file)."""


def dataset_path(data_dir: str | Path, task: str) -> Path:
    """``<data_dir>/<task>.zarr``."""
    return Path(data_dir) / f"{task}.zarr"


@dataclass
class ReplayData:
    """Whole replay buffer in memory. ``images[cam]`` (N, H, W, 3) uint8; ``state``/``action``
    (N, 10) float32; ``episode_ends`` (E,) int64 (exclusive)."""

    path: Path
    task: str
    cameras: tuple[str, ...]
    images: dict[str, np.ndarray]
    state: np.ndarray
    action: np.ndarray
    episode_ends: np.ndarray

    @property
    def num_frames(self) -> int:
        return int(self.state.shape[0])

    @property
    def num_episodes(self) -> int:
        return int(self.episode_ends.shape[0])

    @property
    def image_size(self) -> tuple[int, int]:
        first = self.images[self.cameras[0]]
        return (int(first.shape[1]), int(first.shape[2]))

    @property
    def episode_starts(self) -> np.ndarray:
        return np.concatenate([[0], self.episode_ends[:-1]]).astype(np.int64)

    def episode_index(self) -> tuple[np.ndarray, np.ndarray]:
        """Per frame: ``(episode id (N,) int64, step within the episode (N,) int64)``."""
        lengths = np.diff(np.concatenate([[0], self.episode_ends]))
        episode = np.repeat(np.arange(self.num_episodes), lengths)
        step = np.arange(self.num_frames) - np.repeat(self.episode_starts, lengths)
        return episode, step

    def fingerprint(self) -> str:
        """sha256 (hex, first 16 chars) over task, cameras, episode ends, state, action, images."""
        h = hashlib.sha256()
        h.update(repr((self.task, self.cameras)).encode())
        for arr in (self.episode_ends, self.state, self.action, *(self.images[c] for c in self.cameras)):
            h.update(repr((arr.dtype.str, arr.shape)).encode())
            h.update(np.ascontiguousarray(arr).data)
        return h.hexdigest()[:16]


def load_replay(path: str | Path, cameras: tuple[str, ...] | None = None) -> ReplayData:
    """Read a replay buffer fully into memory, checking keys, dtypes and shapes.

    Raises:
        DatasetError: missing file, missing key, or inconsistent shapes (message names both).
    """
    import zarr

    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: dataset not found")
    try:
        root = zarr.open_group(str(path), mode="r")
    except Exception as exc:  # zarr raises several types for a non-group path
        raise DatasetError(f"{path}: not a zarr group ({exc})") from exc
    attrs = dict(root.attrs)
    cams = tuple(cameras or attrs.get("cameras") or ("front", "wrist"))
    task = str(attrs.get("task", path.stem.removesuffix(".zarr")))

    def read(key: str) -> np.ndarray:
        try:
            return np.asarray(root[key][...])
        except KeyError:
            raise DatasetError(f"{path}: missing key '{key}'") from None

    episode_ends = read("meta/episode_ends").astype(np.int64)
    state = read("data/state").astype(np.float32)
    action = read("data/action").astype(np.float32)
    images = {cam: read(f"data/img_{cam}") for cam in cams}
    n = state.shape[0]
    if state.ndim != 2 or action.ndim != 2 or action.shape[0] != n:
        raise DatasetError(
            f"{path}: data/state {state.shape} and data/action {action.shape} must be (N, dim)"
        )
    for cam, img in images.items():
        if img.dtype != np.uint8 or img.ndim != 4 or img.shape[0] != n or img.shape[-1] != 3:
            raise DatasetError(
                f"{path}: data/img_{cam} must be ({n}, H, W, 3) uint8, got {img.shape} {img.dtype}"
            )
    if episode_ends.ndim != 1 or len(episode_ends) == 0:
        raise DatasetError(f"{path}: meta/episode_ends must be a non-empty 1-D array")
    if np.any(np.diff(episode_ends) <= 0) or episode_ends[0] <= 0 or episode_ends[-1] != n:
        raise DatasetError(
            f"{path}: meta/episode_ends must increase strictly and end at N={n}, got last={episode_ends[-1]}"
        )
    if not (np.isfinite(state).all() and np.isfinite(action).all()):
        raise DatasetError(f"{path}: data/state or data/action contains NaN or inf")
    return ReplayData(path, task, cams, images, state, action, episode_ends)


class SequenceDataset(torch.utils.data.Dataset):
    """Padded (obs history, action chunk) windows over a :class:`ReplayData`.

    ``dataset[i]`` and :meth:`batch` return ``{"images": {cam: (To, H, W, 3) uint8},
    "proprio": (To, 10) float32, "action": (Tp, 10) float32}`` (with a leading B for batch).
    """

    def __init__(self, data: ReplayData, config: PolicyConfig) -> None:
        self.data, self.config = data, config
        missing = [c for c in config.cameras if c not in data.images]
        if missing:
            raise DatasetError(f"{data.path}: dataset lacks camera(s) {missing} required by the config")
        if data.image_size != config.image_size:
            raise DatasetError(
                f"{data.path}: images are {data.image_size}, config expects {config.image_size}"
            )
        if data.state.shape[1] != config.proprio_dim or data.action.shape[1] != config.action_dim:
            raise DatasetError(
                f"{data.path}: state/action dims {data.state.shape[1]}/{data.action.shape[1]} != "
                f"config {config.proprio_dim}/{config.action_dim}"
            )
        to, tp, ta = config.obs_horizon, config.pred_horizon, config.action_horizon
        anchors, starts, ends = [], [], []
        for s, e in zip(data.episode_starts, data.episode_ends, strict=True):
            length = int(e - s)
            last = max(0, length - tp + ta - 1 + to - 1)
            last = min(last, length - 1)
            t = np.arange(last + 1)
            anchors.append(s + t)
            starts.append(np.full_like(t, s))
            ends.append(np.full_like(t, e))
        self.anchor = np.concatenate(anchors)  # (S,) global index of the current step
        self.ep_start = np.concatenate(starts)
        self.ep_end = np.concatenate(ends)

    def __len__(self) -> int:
        return int(self.anchor.shape[0])

    def indices(self, sample_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Global frame indices: obs ``(B, To)`` and action ``(B, Tp)``, clamped to each episode."""
        c = self.config
        t = self.anchor[sample_ids][:, None]
        lo, hi = self.ep_start[sample_ids][:, None], self.ep_end[sample_ids][:, None] - 1
        first = t - (c.obs_horizon - 1)
        obs = np.clip(first + np.arange(c.obs_horizon), lo, hi)
        act = np.clip(first + np.arange(c.pred_horizon), lo, hi)
        return obs, act

    def batch(self, sample_ids: np.ndarray | torch.Tensor) -> dict[str, object]:
        """Gather a batch of samples (``sample_ids`` (B,) ints) as tensors."""
        ids = np.asarray(sample_ids, dtype=np.int64)
        obs, act = self.indices(ids)
        d = self.data
        return {
            "images": {cam: torch.from_numpy(d.images[cam][obs]) for cam in self.config.cameras},
            "proprio": torch.from_numpy(d.state[obs]),
            "action": torch.from_numpy(d.action[act]),
        }

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> dict[str, object]:
        """A batch of ``batch_size`` samples drawn uniformly with replacement."""
        ids = torch.randint(0, len(self), (batch_size,), generator=generator).numpy()
        return self.batch(ids)

    def __getitem__(self, i: int) -> dict[str, object]:
        out = self.batch(np.array([i]))
        return {
            "images": {k: v[0] for k, v in out["images"].items()},  # type: ignore[attr-defined]
            "proprio": out["proprio"][0],  # type: ignore[index]
            "action": out["action"][0],  # type: ignore[index]
        }
