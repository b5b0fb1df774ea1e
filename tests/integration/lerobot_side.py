"""The LeRobot side of tests/integration/test_lerobot_backend.py, run by LeRobot's interpreter
(LeRobot is not importable in the project's environment): measures, prints one JSON document,
and leaves the verdicts to the test.

    python tests/integration/lerobot_side.py roundtrip BUFFER DATASET IMPORTED
    python tests/integration/lerobot_side.py contract CKPT BUFFER
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np


def roundtrip(buffer: Path, dataset: Path, imported: Path) -> dict:
    """The export read back with LeRobot's own ``LeRobotDataset``, against the zarr buffer; and
    the buffer imported from it, against the same."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from aba_domain.replay_buffer import ReplayBuffer

    buf = ReplayBuffer.open(buffer)
    ds = LeRobotDataset("local/roundtrip", root=dataset, video_backend="pyav")
    out: dict = {"episodes": ds.meta.total_episodes, "frames": ds.meta.total_frames, "fps": ds.fps,
                 "buffer_episodes": buf.n_episodes, "buffer_frames": buf.n_steps, "features": sorted(ds.features)}
    state = np.asarray(buf.data["state"][:])
    action = np.asarray(buf.data["action"][:])
    ends = buf.episode_ends
    err = {"state": 0.0, "action": 0.0, "seg_front": 0.0, "episode_index": 0}
    sq = {cam: [] for cam in buf.cameras}
    for i in range(len(ds)):  # every frame through LeRobot's __getitem__ (its video decoding included)
        item = ds[i]
        ep = int(np.searchsorted(ends, i, side="right"))
        err["episode_index"] = max(err["episode_index"], abs(int(item["episode_index"]) - ep))
        err["state"] = max(err["state"], float(np.abs(item["observation.state"].numpy() - state[i]).max()))
        err["action"] = max(err["action"], float(np.abs(item["action"].numpy() - action[i]).max()))
        err["seg_front"] = max(err["seg_front"], float(np.abs(item["aba.seg_front"].numpy()
                                                                 - np.asarray(buf.data["seg_front"][i])).max()))
        for cam in buf.cameras:
            img = item[f"observation.images.{cam}"].permute(1, 2, 0).numpy() * 255.0
            sq[cam].append(float(np.mean((img - np.asarray(buf.data[f"img_{cam}"][i], np.float64)) ** 2)))
    out["max_abs_error"] = err
    out["psnr_db"] = {cam: float(10 * np.log10(255.0**2 / max(np.mean(v), 1e-12))) for cam, v in sq.items()}
    out["tasks"] = sorted(set(ds.meta.tasks.index))
    back = ReplayBuffer.open(imported)
    out["imported"] = {"episode_ends_equal": bool(np.array_equal(back.episode_ends, buf.episode_ends)),
                       "state_equal": bool(np.array_equal(np.asarray(back.data["state"][:]), state)),
                       "action_equal": bool(np.array_equal(np.asarray(back.data["action"][:]), action)),
                       "seg_equal": bool(np.array_equal(np.asarray(back.data["seg_wrist"][:]),
                                                        np.asarray(buf.data["seg_wrist"][:]))),
                       "attrs_equal": back.attrs == json.loads(json.dumps(dict(buf.attrs))),
                       "image_max_abs_error": float(max(np.abs(np.asarray(back.data[f"img_{c}"][:], np.int16)
                                                               - np.asarray(buf.data[f"img_{c}"][:], np.int16)).max()
                                                        for c in buf.cameras))}
    return out


def contract(ckpt: Path, buffer: Path) -> dict:
    """The contract's methods of a LeRobot checkpoint against LeRobot's own inference path."""
    import torch

    from aba_domain.replay_buffer import ReplayBuffer
    from services.policy.lerobot.policy import LeRobotPolicy

    p = LeRobotPolicy(ckpt)
    c = p.config
    buf = ReplayBuffer.open(buffer)
    n = 2 * c.obs_horizon
    imgs = {cam: np.asarray(buf.data[f"img_{cam}"][:n]).reshape(2, c.obs_horizon, *c.image_size, 3) for cam in c.cameras}
    q = np.asarray(buf.data["state"][:n]).reshape(2, c.obs_horizon, -1)
    z = p.encode_history(imgs, q)
    a = p.act_from_embeddings(z, 7)
    # LeRobot's own path: its pre-processor, then generate_actions from the same initial noise
    batch = {"observation.state": torch.from_numpy(q),
             **{f"observation.images.{cam}": torch.from_numpy(v).permute(0, 1, 4, 2, 3).float() / 255.0
                for cam, v in imgs.items()}}
    flat = p.pre({k: v.reshape(n, *v.shape[2:]) for k, v in batch.items()})
    nb = {k: flat[k].reshape(2, c.obs_horizon, *flat[k].shape[1:]) for k in batch}
    nb["observation.images"] = torch.stack([nb[k] for k in p.image_keys], dim=-4)
    noise = torch.randn((2, c.pred_horizon, c.action_dim), generator=torch.Generator().manual_seed(7))
    with torch.no_grad():
        ref = p.post(p.policy.diffusion.generate_actions(nb, noise=noise)).numpy()
    lo, hi = c.action_slice.start, c.action_slice.stop
    shared = p.act_from_embeddings(np.repeat(z[:1], 3, axis=0), 7, shared_noise=True)
    errors = {}
    for name, call in {"encode": lambda: p.encode({cam: v[:, 0] for cam, v in imgs.items()}, q[:, 0, :3]),
                       "act": lambda: p.act_from_embeddings(z[:, :, :-1], 7)}.items():
        try:
            call()
            errors[name] = None
        except ValueError as exc:
            errors[name] = str(exc)
    return {"z_shape": list(z.shape), "actions_shape": list(a.shape), "embed_dim": c.embed_dim,
            "z_proprio_tail_in_unit_range": bool(np.abs(z[..., -10:]).max() <= 1.0 + 1e-5),
            "vs_generate_actions": float(np.abs(ref - a[:, lo:hi]).max()),
            "same_seed_same_actions": float(np.abs(p.act_from_embeddings(z, 7) - a).max()),
            "other_seed_differs": float(np.abs(p.act_from_embeddings(z, 8) - a).max()),
            "shared_noise_rows_equal": float(np.abs(shared - shared[:1]).max()),
            "bad_shape_errors": errors, "execute": [lo, hi]}


if __name__ == "__main__":
    what, *paths = sys.argv[1:]
    doc = roundtrip(*map(Path, paths)) if what == "roundtrip" else contract(*map(Path, paths))
    print(json.dumps(doc))
