"""The demonstrations as a ``LeRobotDataset`` (v3.0), with LeRobot's own writer and loader; and back.

Export (:func:`export_dataset`): one LeRobot episode per replay-buffer episode, at the buffer's
control rate (10 fps); per frame

====================================  ==================  =========================================
feature                               shape, dtype        from the replay buffer
====================================  ==================  =========================================
``observation.images.<cam>``          (H, W, 3) video     ``data/img_<cam>`` (AV1 in MP4, lossy)
``observation.state``                 (10,) float32       ``data/state`` (``aba_proto.spaces``)
``action``                            (10,) float32       ``data/action``
``aba.seg_<cam>``                     (H, W) uint8        ``data/seg_<cam>`` (semantic label ids)
``task``                              str                 ``"<task>: <condition>"``
====================================  ==================  =========================================

and ``meta/aba.json``: the buffer's root attributes (labels, each episode's condition, object,
seed, sub-goals) and its fingerprint. Import (:func:`import_dataset`) writes a replay buffer from
such a dataset: state, action, masks and attributes exactly, images as decoded from the videos.
Needs ``lerobot`` (its environment: :mod:`services.policy.lerobot`).
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from aba_domain.replay_buffer import ReplayBuffer
from aba_proto.spaces import ACTION_FIELDS, CONTROL_HZ, PROPRIO_FIELDS

from . import ABA_META_FILE, ACTION_KEY, IMAGE_KEY, SEG_KEY, STATE_KEY

log = logging.getLogger(__name__)
ROBOT_TYPE = "franka_panda"
DEFAULT_REPO_ID = "aba/{task}"


def _names(fields: dict[str, slice]) -> list[str]:
    """Per-dimension names: ``pos.0 … rot6d.5, gripper``."""
    out = []
    for name, sl in fields.items():
        n = sl.stop - sl.start
        out += [name] if n == 1 else [f"{name}.{i}" for i in range(n)]
    return out


def features_of(buf: ReplayBuffer) -> dict[str, dict[str, Any]]:
    """The LeRobot features of a replay buffer's arrays (the table in the module docstring)."""
    h, w = buf.image_size
    feats: dict[str, dict[str, Any]] = {}
    for cam in buf.cameras:
        feats[IMAGE_KEY.format(cam=cam)] = {"dtype": "video", "shape": (h, w, 3), "names": ["height", "width", "channels"]}
    feats[STATE_KEY] = {"dtype": "float32", "shape": (len(_names(PROPRIO_FIELDS)),), "names": _names(PROPRIO_FIELDS)}
    feats[ACTION_KEY] = {"dtype": "float32", "shape": (len(_names(ACTION_FIELDS)),), "names": _names(ACTION_FIELDS)}
    for cam in buf.cameras:
        if f"seg_{cam}" in buf.data:
            feats[SEG_KEY.format(cam=cam)] = {"dtype": "uint8", "shape": (h, w), "names": ["height", "width"]}
    return feats


def _task_text(task: str, episode: dict[str, Any]) -> str:
    return f"{task}: {episode.get('condition') or episode.get('object') or 'demonstration'}"


def export_dataset(buffer: str | Path, root: str | Path, repo_id: str | None = None, episodes: int | None = None,
                   overwrite: bool = False, progress: bool = True) -> Path:
    """Write the replay buffer at ``buffer`` as a LeRobotDataset at ``root`` (its first
    ``episodes`` episodes, default all); returns ``root``. ``root`` must not exist unless
    ``overwrite``."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from rich.progress import track

    buf = ReplayBuffer.open(buffer)
    root = Path(root)
    if root.exists():
        if not overwrite:
            raise FileExistsError(f"{root} exists (pass overwrite to replace it)")
        shutil.rmtree(root)
    n_ep = buf.n_episodes if episodes is None else min(int(episodes), buf.n_episodes)
    meta_eps = list(buf.attrs.get("episodes") or [{}] * buf.n_episodes)
    feats = features_of(buf)
    ds = LeRobotDataset.create(repo_id or DEFAULT_REPO_ID.format(task=buf.task), fps=round(CONTROL_HZ),
                               features=feats, root=root, robot_type=ROBOT_TYPE, use_videos=True)
    for i in track(range(n_ep), description="LeRobot export", disable=not progress):
        ep = buf.episode(i)
        text = _task_text(buf.task, meta_eps[i] if i < len(meta_eps) else {})
        for t in range(len(ep["state"])):
            frame: dict[str, Any] = {"task": text, STATE_KEY: ep["state"][t].astype(np.float32),
                                     ACTION_KEY: ep["action"][t].astype(np.float32)}
            for cam in buf.cameras:
                frame[IMAGE_KEY.format(cam=cam)] = ep[f"img_{cam}"][t]
                if SEG_KEY.format(cam=cam) in feats:
                    frame[SEG_KEY.format(cam=cam)] = ep[f"seg_{cam}"][t]
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    attrs = dict(buf.attrs, episodes=meta_eps[:n_ep])
    doc = {"format": "aba-replay-buffer", "version": 1, "attrs": attrs, "source": str(buf.path),
           "source_fingerprint": buf.fingerprint() if n_ep == buf.n_episodes else None,
           "source_episodes": n_ep, "rows": int(buf.episode_ends[n_ep - 1])}
    (root / ABA_META_FILE).write_text(json.dumps(doc, indent=1, default=_jsonable) + "\n")
    log.info("wrote %s: %d episodes, %d frames", root, n_ep, doc["rows"])
    return root


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"{type(x).__name__} is not JSON-serialisable")


def open_dataset(root: str | Path, repo_id: str | None = None) -> Any:
    """LeRobot's own loader on a local dataset folder (nothing is fetched from a hub)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    if not (root / "meta" / "info.json").is_file():
        raise FileNotFoundError(f"{root}: not a LeRobotDataset (no meta/info.json)")
    # PyAV: its wheel carries FFmpeg (torchcodec, LeRobot's default, needs a system FFmpeg)
    return LeRobotDataset(repo_id or f"local/{root.name}", root=root, video_backend="pyav")


def episode_frames(ds: Any, episode: int) -> dict[str, np.ndarray]:
    """One episode of a LeRobotDataset as arrays: ``state``, ``action`` (T, 10) float32, each
    camera's images ``img_<cam>`` (T, H, W, 3) uint8 decoded from its video, ``seg_<cam>``."""
    ep = ds.meta.episodes[episode]
    lo, hi = int(ep["dataset_from_index"]), int(ep["dataset_to_index"])
    rows = ds.hf_dataset.select(range(lo, hi))
    out: dict[str, np.ndarray] = {"state": np.stack([np.asarray(r, np.float32) for r in rows[STATE_KEY]]),
                                  "action": np.stack([np.asarray(r, np.float32) for r in rows[ACTION_KEY]])}
    times = [float(t) for t in rows["timestamp"]]
    videos = ds._query_videos({k: times for k in ds.meta.video_keys}, episode)  # (T, C, H, W) float in [0, 1]
    for key, frames in videos.items():
        cam = key.rsplit(".", 1)[-1]
        out[f"img_{cam}"] = (frames.permute(0, 2, 3, 1).clamp(0, 1).numpy() * 255.0 + 0.5).astype(np.uint8)
    for key in ds.features:
        if key.startswith("aba.seg_"):
            out[key.removeprefix("aba.")] = np.stack([np.asarray(r, np.uint8) for r in rows[key]])
    return out


def import_dataset(root: str | Path, buffer: str | Path, repo_id: str | None = None, progress: bool = True) -> ReplayBuffer:
    """Write the LeRobotDataset at ``root`` as a replay buffer at ``buffer`` (``<task>.zarr``);
    a dataset without ``meta/aba.json`` gets the attributes its features imply."""
    from rich.progress import track

    ds = open_dataset(root, repo_id)
    meta_file = Path(root) / ABA_META_FILE
    if meta_file.is_file():
        attrs = json.loads(meta_file.read_text())["attrs"]
    else:
        cams = [k.rsplit(".", 1)[-1] for k in ds.meta.video_keys]
        h = int(ds.features[ds.meta.video_keys[0]]["shape"][0])
        attrs = {"task": Path(buffer).stem, "cameras": cams, "image_size": h, "control_hz": float(ds.fps),
                 "episodes": [{} for _ in range(ds.meta.total_episodes)]}
    eps = (episode_frames(ds, i) for i in track(range(ds.meta.total_episodes), description="LeRobot import",
                                                disable=not progress))
    return ReplayBuffer.write(buffer, eps, attrs)
