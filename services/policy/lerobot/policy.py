"""A LeRobot ``DiffusionPolicy`` behind the policy contract (docs/policy-contract.md).

The checkpoint folder is the project's (``config.json`` with ``"backend": "lerobot"``, and the
ID side ``aba bank`` builds) around LeRobot's own policy folder in ``<ckpt>/lerobot/``
(``config.json``, ``model.safetensors``, the pre- and post-processors with the dataset's
normalisation statistics), loaded with LeRobot's ``from_pretrained``.

* ``E(o)`` of one frame is the policy's global conditioning of that frame, which
  ``DiffusionModel._prepare_global_conditioning`` builds as ``[state normalised (10), image
  features per camera (2·keypoints each)]``, served in the contract's order: ``[image features…,
  state (10)]`` (the embedding ends with the normalised proprioception). A history's
  conditioning is its frames' conditionings concatenated, so LeRobot's global conditioning is
  ``(B, To, D)`` put back in LeRobot's order and reshaped to ``(B, To·D)``.
* ``act_from_embeddings`` is ``DiffusionModel.conditional_sample`` from that conditioning and the
  seed's noise (``torch.randn`` of ``torch.Generator().manual_seed(seed)``, as the project's
  backends draw it), then LeRobot's post-processor (the action's unnormalisation).

Shapes: as :mod:`services.policy.contract`. Needs ``lerobot`` (its environment).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from lerobot.policies.factory import make_pre_post_processors

from aba_proto.spaces import PROPRIO_DIM

from ..checkpoint_info import CheckpointError, read_checkpoint_info, sha256_file
from ..contract import check_embeddings, check_frames, encode_history
from . import IMAGE_KEY, LEROBOT_MODEL, LEROBOT_SUBDIR, STATE_KEY


def seeded(seed: int) -> torch.Generator:
    """The noise generator of a request's seed (its low 63 bits), as :mod:`..torch_policy`'s."""
    return torch.Generator().manual_seed(int(seed) & 0x7FFF_FFFF_FFFF_FFFF)


class LeRobotPolicy:
    """One task's LeRobot diffusion policy, answering in numpy on the CPU."""

    def __init__(self, ckpt: Path, task: str | None = None, threads: int = 1) -> None:
        torch.set_num_threads(threads)
        info = read_checkpoint_info(ckpt, task=task)
        if info.backend != "lerobot":
            raise CheckpointError(f"{ckpt}: a checkpoint of backend {info.backend!r}, not a LeRobot policy")
        folder = Path(ckpt) / LEROBOT_SUBDIR
        model = folder / LEROBOT_MODEL
        if not model.is_file() or sha256_file(model) != info.model_sha256:
            raise CheckpointError(f"{model}: missing, or its sha256 does not match config.json's")
        self.info, self.config, self.folder = info, info.config, folder
        try:
            self.policy = DiffusionPolicy.from_pretrained(str(folder), local_files_only=True)
            self.pre, self.post = make_pre_post_processors(self.policy.config, pretrained_path=str(folder))
        except (OSError, ValueError, KeyError, RuntimeError) as exc:
            raise CheckpointError(f"{folder}: not a loadable LeRobot diffusion policy ({exc})") from exc
        self.policy.to("cpu").eval()
        lr = self.policy.config
        self.image_keys = list(lr.image_features)
        cams = [k.rsplit(".", 1)[-1] for k in self.image_keys]
        c = self.config
        if cams != list(c.cameras) or lr.n_obs_steps != c.obs_horizon or lr.horizon != c.pred_horizon:
            raise CheckpointError(f"{ckpt}: config.json's contract (cameras {list(c.cameras)}, To {c.obs_horizon}, "
                                  f"Tp {c.pred_horizon}) is not the LeRobot policy's ({cams}, {lr.n_obs_steps}, "
                                  f"{lr.horizon})")
        d = lr.robot_state_feature.shape[0] + len(cams) * 2 * lr.spatial_softmax_num_keypoints
        if d != c.embed_dim:
            raise CheckpointError(f"{ckpt}: the LeRobot policy's conditioning per step is {d}, config.json says "
                                  f"{c.embed_dim}")

    def encode(self, images: Mapping[str, np.ndarray], proprio: np.ndarray) -> np.ndarray:
        """``{cam: (B, H, W, 3)}`` uint8 + ``(B, 10)`` → ``(B, D)`` float32: each frame's global
        conditioning, as ``[each camera's spatial-softmax keypoints…, normalised state (10)]``."""
        q, frames = check_frames(images, proprio, self.config)
        batch: dict[str, torch.Tensor] = {STATE_KEY: torch.from_numpy(q)}
        for cam, img in frames.items():
            x = torch.from_numpy(np.ascontiguousarray(img)).permute(0, 3, 1, 2).float()
            batch[IMAGE_KEY.format(cam=cam)] = x / 255.0 if img.dtype == np.uint8 else x
        with torch.inference_mode():
            batch = self.pre(batch)
            one_step = {STATE_KEY: batch[STATE_KEY][:, None],  # each frame as a history of one
                        "observation.images": torch.stack([batch[k] for k in self.image_keys], dim=-4)[:, None]}
            z = self.policy.diffusion._prepare_global_conditioning(one_step).numpy()
        return np.concatenate([z[:, PROPRIO_DIM:], z[:, :PROPRIO_DIM]], axis=-1).astype(np.float32)

    def encode_history(self, images: Mapping[str, np.ndarray], proprio: np.ndarray) -> np.ndarray:
        """``{cam: (B, To, H, W, 3)}`` + ``(B, To, 10)`` → ``(B, To, D)``."""
        return encode_history(self.encode, images, proprio)

    def act_from_embeddings(self, z_hist: np.ndarray, seed: int, shared_noise: bool = False) -> np.ndarray:
        """``(B, To, D)`` → ``(B, Tp, 10)``: conditional sampling from the given conditioning
        (one noise draw for every row with ``shared_noise``)."""
        c = self.config
        z = check_embeddings(z_hist, c.obs_horizon, c.embed_dim)
        b = z.shape[0]
        cond = torch.from_numpy(np.concatenate([z[..., -PROPRIO_DIM:], z[..., :-PROPRIO_DIM]], axis=-1).reshape(b, -1))
        shape = (1 if shared_noise else b, c.pred_horizon, c.action_dim)
        noise = torch.randn(shape, generator=seeded(seed)).expand(b, -1, -1).contiguous()
        with torch.inference_mode():
            x = self.policy.diffusion.conditional_sample(b, global_cond=cond, generator=seeded(seed), noise=noise)
            actions = self.post(x)
        return actions.numpy().astype(np.float32)
