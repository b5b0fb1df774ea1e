"""The diffusion_policy sequence sampler over a replay buffer loaded in memory
(:class:`aba_domain.replay_buffer.ReplayBuffer`).

Sampling (To = obs_horizon, Tp = pred_horizon, Ta = action_horizon): a sample is anchored at the
current step ``t`` of an episode of length L; observations ``t-To+1 .. t`` (indices before the
episode start repeat the first frame) and actions ``t-To+1 .. t-To+Tp`` (indices past the end
repeat the last action). ``t`` ranges over ``0 .. max(0, L - Tp + Ta - 1 + To - 1)``, i.e. the
diffusion_policy convention with pad_before = To-1, pad_after = Ta-1.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch

from aba_domain.replay_buffer import DatasetError, ReplayBuffer

from .config import PolicyConfig


class SequenceDataset(torch.utils.data.Dataset):
    """Padded (obs history, action chunk) windows over a loaded :class:`ReplayBuffer`.

    ``dataset[i]`` and :meth:`batch` return ``{"images": {cam: (To, H, W, 3) uint8},
    "proprio": (To, 10) float32, "action": (Tp, 10) float32}`` (with a leading B for batch).
    """

    def __init__(self, data: ReplayBuffer, config: PolicyConfig,
                 condition_weights: Mapping[str, float] | None = None) -> None:
        """``condition_weights``: condition → relative sampling weight of its episodes' samples
        (unnamed conditions weigh 1); ``None`` or empty draws every sample uniformly."""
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
        self.weights = self._sample_weights(condition_weights) if condition_weights else None

    def _sample_weights(self, condition_weights: Mapping[str, float]) -> torch.Tensor:
        """(S,) float64 weight of each sample, from its episode's condition."""
        conditions = self.data.episode_conditions()
        unknown = sorted(set(condition_weights) - set(conditions))
        if unknown:
            raise DatasetError(f"{self.data.path}: no episodes of condition(s) {unknown} to weight "
                               f"(it has {sorted(set(conditions))})")
        bad = {k: v for k, v in condition_weights.items() if not (np.isfinite(v) and v > 0)}
        if bad:
            raise ValueError(f"condition weights must be positive and finite, got {bad}")
        per_episode = np.array([float(condition_weights.get(c, 1.0)) for c in conditions])
        episode, _ = self.data.episode_index()
        return torch.from_numpy(per_episode[episode[self.anchor]])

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
        """A batch of ``batch_size`` samples drawn with replacement, uniformly or by the weights."""
        if self.weights is None:
            ids = torch.randint(0, len(self), (batch_size,), generator=generator).numpy()
        else:
            ids = torch.multinomial(self.weights, batch_size, replacement=True, generator=generator).numpy()
        return self.batch(ids)

    def __getitem__(self, i: int) -> dict[str, object]:
        out = self.batch(np.array([i]))
        return {
            "images": {k: v[0] for k, v in out["images"].items()},  # type: ignore[attr-defined]
            "proprio": out["proprio"][0],  # type: ignore[index]
            "action": out["action"][0],  # type: ignore[index]
        }
