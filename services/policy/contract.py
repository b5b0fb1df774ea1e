"""The policy contract in code (docs/policy-contract.md): what the policy service serves of any
policy, whoever wrote it. :class:`ServedPolicy` is the shape every backend has (the project's
exported and torch policies, the LeRobot backend); :func:`encode_history` and
:func:`check_embeddings` are the parts of it that do not depend on the network.

Shapes: images ``{cam: (B, H, W, 3)}`` uint8; proprio ``(B, 10)``; histories add ``To`` after
``B``; embeddings ``(B, To, D)``; actions ``(B, Tp, 10)`` float32, absolute and unnormalised.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, Protocol

import numpy as np


class ServedPolicy(Protocol):
    """One task's policy as the service serves it. ``config`` has ``cameras``, ``image_size``,
    ``obs_horizon`` (To), ``pred_horizon`` (Tp), ``action_dim``, ``proprio_dim``, ``embed_dim``
    (D) and ``action_slice`` (the rows of a plan to execute)."""

    config: Any

    def encode(self, images: Mapping[str, np.ndarray], proprio: np.ndarray) -> np.ndarray: ...

    def encode_history(self, images: Mapping[str, np.ndarray], proprio: np.ndarray) -> np.ndarray: ...

    def act_from_embeddings(self, z_hist: np.ndarray, seed: int, shared_noise: bool = False) -> np.ndarray: ...


def check_frames(images: Mapping[str, np.ndarray], proprio: np.ndarray, config: Any) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """``(proprio (B, 10) float32, {cam: (B, H, W, 3)} for each of the config's cameras})`` of an
    ``encode`` request; ValueError naming what does not fit the config."""
    q = np.asarray(proprio, np.float32)
    if q.ndim != 2 or q.shape[-1] != config.proprio_dim:
        raise ValueError(f"proprio must be (B, {config.proprio_dim}), got {tuple(q.shape)}")
    missing = [cam for cam in config.cameras if cam not in images]
    if missing:
        raise ValueError(f"images lack camera(s) {missing}; expected {list(config.cameras)}")
    out = {}
    h, w = config.image_size
    for cam in config.cameras:
        img = np.asarray(images[cam])
        if img.ndim != 4 or tuple(img.shape[1:3]) != (h, w) or img.shape[0] != q.shape[0]:
            raise ValueError(f"images[{cam!r}] must be (B={q.shape[0]}, {h}, {w}, 3), got {tuple(img.shape)}")
        out[cam] = img
    return q, out


def encode_history(encode: Callable[[Mapping[str, np.ndarray], np.ndarray], np.ndarray],
                   images: Mapping[str, np.ndarray], proprio: np.ndarray) -> np.ndarray:
    """``{cam: (B, To, H, W, 3)}`` + ``(B, To, 10)`` → ``(B, To, D)`` by ``encode`` on the
    ``B·To`` frames (each frame's embedding depends on that frame alone)."""
    q = np.asarray(proprio, np.float32)
    if q.ndim != 3:
        raise ValueError(f"proprio must be (B, To, {q.shape[-1] if q.ndim else '?'}), got {tuple(q.shape)}")
    b, to = q.shape[:2]
    flat = {}
    for cam, img in images.items():
        img = np.asarray(img)
        if img.ndim != 5 or tuple(img.shape[:2]) != (b, to):
            raise ValueError(f"images[{cam!r}] must be (B={b}, To={to}, H, W, 3), got {tuple(img.shape)}")
        flat[cam] = img.reshape(b * to, *img.shape[2:])
    return encode(flat, q.reshape(b * to, -1)).reshape(b, to, -1)


def check_embeddings(z_hist: np.ndarray, obs_horizon: int, embed_dim: int) -> np.ndarray:
    """``z_hist`` as ``(B, To, D)`` float32 (a single ``(To, D)`` history gets ``B = 1``);
    ValueError naming the expected shape otherwise."""
    z = np.asarray(z_hist, np.float32)
    if z.ndim == 2:
        z = z[None]
    if z.ndim != 3 or z.shape[1:] != (obs_horizon, embed_dim):
        raise ValueError(f"z_hist must be (B, {obs_horizon}, {embed_dim}), got {tuple(z.shape)}")
    return z
