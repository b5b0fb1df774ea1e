"""A small synthetic replay buffer (the layout of :mod:`aba_domain.replay_buffer`), for tests and benchmarks.

Each episode moves the TCP in a straight line towards a goal whose position is drawn as a
coloured square in the front image (the wrist image shows a square whose size follows the
distance to the goal), so actions depend on both images and proprioception.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from aba_domain.replay_buffer import ReplayBuffer, dataset_path
from aba_proto.spaces import ACTION_DIM, PROPRIO_DIM

from .config import PolicyConfig


def write_synthetic_dataset(
    data_dir: str | Path,
    task: str = "toy",
    num_episodes: int = 4,
    episode_length: int | tuple[int, int] = (20, 28),
    image_size: int = 32,
    seed: int = 0,
    skip_keys: tuple[str, ...] = (),
) -> Path:
    """Write ``<data_dir>/<task>.zarr`` and return its path.

    Args:
        episode_length: fixed length, or an inclusive ``(min, max)`` range drawn per episode.
        skip_keys: array keys (e.g. ``"data/action"``) to leave out, to test error handling.
    """
    import zarr

    rng = np.random.default_rng(seed)
    imgs: dict[str, list[np.ndarray]] = {"front": [], "wrist": []}
    states, actions, ends, episodes = [], [], [], []
    rot6d = np.array([1.0, 0.0, 0.0, 0.0, -1.0, 0.0], dtype=np.float32)  # gripper pointing down
    n = 0
    for ep in range(num_episodes):
        length = (
            episode_length
            if isinstance(episode_length, int)
            else int(rng.integers(*episode_length, endpoint=True))
        )
        start = np.array([0.4, 0.0, 0.3]) + rng.uniform(-0.05, 0.05, 3)
        goal = np.array([0.5, 0.0, 0.05]) + np.concatenate([rng.uniform(-0.15, 0.15, 2), [0.0]])
        pos = start + (goal - start) * np.linspace(0.0, 1.0, length + 1)[:, None]
        grip = (np.arange(length + 1) > length * 0.7).astype(np.float32)
        for t in range(length):
            state = np.concatenate([pos[t], rot6d, [0.08 * (1.0 - grip[t])]]).astype(np.float32)
            action = np.concatenate([pos[t + 1], rot6d, [grip[t + 1]]]).astype(np.float32)
            states.append(state)
            actions.append(action)
            imgs["front"].append(_square(image_size, goal[:2], 0.2, (230, 40, 40)))
            dist = float(np.linalg.norm(goal - pos[t]))
            imgs["wrist"].append(
                _square(
                    image_size, np.array([0.5, 0.0]), 0.05 + 0.3 * (1 - min(dist / 0.4, 1)), (40, 200, 60)
                )
            )
        n += length
        ends.append(n)
        episodes.append({"index": ep, "condition": ("toy-a", "toy-b")[ep % 2], "length": length,
                         "goal": goal.tolist(), "seed": 1000 * seed + ep})

    arrays = {
        "img_front": np.stack(imgs["front"]),
        "img_wrist": np.stack(imgs["wrist"]),
        "seg_front": np.zeros((n, image_size, image_size), np.uint8),
        "seg_wrist": np.zeros((n, image_size, image_size), np.uint8),
        "state": np.stack(states),
        "action": np.stack(actions),
    }
    assert arrays["state"].shape[1] == PROPRIO_DIM and arrays["action"].shape[1] == ACTION_DIM
    starts = [0, *ends[:-1]]
    path = dataset_path(data_dir, task)
    ReplayBuffer.write(path, ({k: v[a:b] for k, v in arrays.items()} for a, b in zip(starts, ends, strict=True)),
                       {"task": task, "image_size": [image_size, image_size], "cameras": ["front", "wrist"],
                        "episodes": episodes})
    if skip_keys:  # a malformed buffer, for the readers' error handling
        root = zarr.open_group(str(path), mode="r+")
        for key in skip_keys:
            group, name = key.split("/")
            del root[group][name]
    return path


def _square(size: int, xy: np.ndarray, half: float, color: tuple[int, int, int]) -> np.ndarray:
    """(size, size, 3) uint8 grey image with a square centred at table position ``xy`` (metres)."""
    img = np.full((size, size, 3), 90, np.uint8)
    cx = int((xy[0] - 0.3) / 0.4 * size)
    cy = int((xy[1] + 0.2) / 0.4 * size)
    r = max(1, int(half * size / 2))
    img[max(0, cy - r) : cy + r, max(0, cx - r) : cx + r] = color
    return img


def tiny_config(image_size: int = 32, **overrides: object) -> PolicyConfig:
    """A very small :class:`PolicyConfig` for fast tests (≈ 110 k parameters)."""
    kwargs: dict[str, object] = {
        "image_size": image_size,
        "crop_size": image_size - 4,
        "encoder_stem_width": 8,
        "encoder_widths": (8, 16),
        "num_keypoints": 8,
        "camera_feature_dim": 16,
        "unet_dims": (16, 32),
        "step_embed_dim": 16,
        "num_inference_steps": 4,
        "batch_size": 8,
        "warmup_steps": 2,
    }
    kwargs.update(overrides)
    return PolicyConfig(**kwargs)  # type: ignore[arg-type]
