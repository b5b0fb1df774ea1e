"""A small synthetic replay buffer in the sim's zarr layout, for tests and benchmarks.

Each episode moves the TCP in a straight line towards a goal whose position is drawn as a
coloured square in the front image (the wrist image shows a square whose size follows the
distance to the goal), so actions depend on both images and proprioception.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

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
        episodes.append({"index": ep, "length": length, "goal": goal.tolist(), "seed": seed})

    root = zarr.open_group(str(dataset_path := Path(data_dir) / f"{task}.zarr"), mode="w")
    arrays = {
        "data/img_front": np.stack(imgs["front"]),
        "data/img_wrist": np.stack(imgs["wrist"]),
        "data/seg_front": np.zeros((n, image_size, image_size), np.uint8),
        "data/seg_wrist": np.zeros((n, image_size, image_size), np.uint8),
        "data/state": np.stack(states),
        "data/action": np.stack(actions),
        "meta/episode_ends": np.asarray(ends, dtype=np.int64),
    }
    assert arrays["data/state"].shape[1] == PROPRIO_DIM and arrays["data/action"].shape[1] == ACTION_DIM
    for key, arr in arrays.items():
        if key in skip_keys:
            continue
        chunks = (min(len(arr), 64), *arr.shape[1:]) if arr.ndim > 1 else (len(arr),)
        root.create_array(key, data=arr, chunks=chunks)
    root.attrs.update(
        {
            "task": task,
            "image_size": [image_size, image_size],
            "cameras": ["front", "wrist"],
            "episodes": episodes,
        }
    )
    return dataset_path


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


def write_bimodal_dataset(
    data_dir: str | Path,
    task: str = "toy-bimodal",
    num_episodes: int = 100,
    image_size: int = 96,
    seed: int = 0,
) -> Path:
    """A sweep-like task for learning checks: reach the object, then sweep it +y if it is red,
    −y if it is blue (half the episodes each). 30 reach steps + 30 sweep steps per episode.

    ``attrs["episodes"][i]["mode"]`` is +1 (red) or −1 (blue).
    """
    import zarr

    rng = np.random.default_rng(seed)
    rot6d = np.array([1.0, 0.0, 0.0, 0.0, -1.0, 0.0], dtype=np.float32)
    front, wrist, states, actions, ends, episodes = [], [], [], [], [], []
    n = 0
    for ep in range(num_episodes):
        mode = 1 if ep % 2 == 0 else -1
        color = (220, 40, 40) if mode > 0 else (40, 60, 220)
        obj = np.array([0.5 + rng.uniform(-0.08, 0.08), rng.uniform(-0.08, 0.08), 0.02])
        start = np.array([0.4, 0.0, 0.25]) + rng.uniform(-0.03, 0.03, 3)
        reach = start + (obj + np.array([0.0, -0.06 * mode, 0.01]) - start) * np.linspace(0, 1, 31)[:, None]
        sweep = reach[-1] + np.outer(np.linspace(0, 1, 31), [0.0, 0.15 * mode, 0.0])
        path = np.concatenate([reach, sweep[1:]])  # (61, 3)
        for t in range(60):
            obj_now = obj + ([0.0, path[t, 1] - reach[-1, 1] + 0.06 * mode, 0.0] if t > 30 else 0.0)
            states.append(np.concatenate([path[t], rot6d, [0.04]]).astype(np.float32))
            actions.append(np.concatenate([path[t + 1], rot6d, [0.0]]).astype(np.float32))
            img = _square(image_size, obj_now[:2], 0.06, color)
            tool = _square(image_size, path[t, :2], 0.03, (240, 240, 240))
            mask = tool.sum(-1) == 720
            img[mask] = tool[mask]
            front.append(img)
            rel = (obj_now[:2] - path[t, :2]) + np.array([0.5, 0.0])
            wrist.append(_square(image_size, rel, 0.1, color))
        n += 60
        ends.append(n)
        episodes.append({"index": ep, "length": 60, "mode": mode, "object": obj.tolist()})
    root = zarr.open_group(str(path_out := Path(data_dir) / f"{task}.zarr"), mode="w")
    arrays = {
        "data/img_front": np.stack(front),
        "data/img_wrist": np.stack(wrist),
        "data/state": np.stack(states),
        "data/action": np.stack(actions),
        "meta/episode_ends": np.asarray(ends, dtype=np.int64),
    }
    for key, arr in arrays.items():
        chunks = (min(len(arr), 256), *arr.shape[1:]) if arr.ndim > 1 else (len(arr),)
        root.create_array(key, data=arr, chunks=chunks)
    root.attrs.update(
        {
            "task": task,
            "image_size": [image_size, image_size],
            "cameras": ["front", "wrist"],
            "episodes": episodes,
        }
    )
    return path_out
