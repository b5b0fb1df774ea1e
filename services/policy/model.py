"""The diffusion policy π(a_{t-To+1 : t-To+Tp} | z_{t-To+1 : t}) with a first-class embedding API.

Shapes (B batch, To = obs_horizon, Tp = pred_horizon, D = embed_dim, A = action_dim = 10):

* ``encode(images {cam: (B, H, W, 3)}, proprio (B, 10)) → z (B, D)``, one observation each;
* ``encode_history(images {cam: (B, To, H, W, 3)}, proprio (B, To, 10)) → z_hist (B, To, D)``;
* ``act_from_embeddings(z_hist (B, To, D), generator) → actions (B, Tp, 10)``, unnormalised,
  absolute TCP targets (layout ``aba_proto.spaces``); execute rows ``config.action_slice``;
* ``act(images, proprio, generator) = act_from_embeddings(encode_history(images, proprio))``.

``z = concat(f_cam for cam in config.cameras, normalised proprio in [-1, 1])``; f_cam is the
``camera_feature_dim`` image feature of that camera. ABA replaces rows of ``z_hist`` by means of
retrieved in-distribution embeddings and calls :meth:`DiffusionPolicy.act_from_embeddings`.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler
from torch import nn

from .config import PolicyConfig
from .encoder import ImageEncoder, center_crop, random_crop, to_float_nchw
from .normalizer import MinMaxNormalizer
from .unet import ConditionalUnet1D

ArrayLike = torch.Tensor | np.ndarray


def _tensor(x: ArrayLike, device: torch.device) -> torch.Tensor:
    return torch.as_tensor(x).to(device)


class DiffusionPolicy(nn.Module):
    """Per-camera image encoders + proprio normaliser (the embedding E) and a conditional U-Net
    denoiser trained with DDPM (diffusers ``DDPMScheduler``), sampled with DDIM."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        self.encoders = nn.ModuleDict(
            {
                cam: ImageEncoder(
                    c.encoder_stem_width, c.encoder_widths, c.num_keypoints, c.camera_feature_dim
                )
                for cam in c.cameras
            }
        )
        self.proprio_normalizer = MinMaxNormalizer(c.proprio_dim)
        self.action_normalizer = MinMaxNormalizer(c.action_dim)
        self.unet = ConditionalUnet1D(
            input_dim=c.action_dim,
            global_cond_dim=c.obs_horizon * c.embed_dim,
            dims=c.unet_dims,
            step_embed_dim=c.step_embed_dim,
            kernel_size=c.unet_kernel_size,
            n_groups=c.unet_n_groups,
        )
        sched_kwargs = {
            "num_train_timesteps": c.num_train_timesteps,
            "beta_schedule": c.beta_schedule,
            "clip_sample": c.clip_sample,
            "prediction_type": c.prediction_type,
        }
        self.train_scheduler = DDPMScheduler(**sched_kwargs)
        self.inference_scheduler = DDIMScheduler(
            **sched_kwargs, set_alpha_to_one=True, timestep_spacing="trailing"
        )
        self.inference_scheduler.set_timesteps(c.num_inference_steps)

    # --- properties --------------------------------------------------------------------------
    @property
    def embed_dim(self) -> int:
        """D, size of z = E(o)."""
        return self.config.embed_dim

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def num_parameters(self) -> dict[str, int]:
        """Parameter counts: ``{"encoder": ..., "unet": ..., "total": ...}``."""
        enc = sum(p.numel() for p in self.encoders.parameters())
        unet = sum(p.numel() for p in self.unet.parameters())
        return {"encoder": enc, "unet": unet, "total": enc + unet}

    # --- embedding ---------------------------------------------------------------------------
    def _crop(self, x: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        if self.training:
            return random_crop(x, self.config.crop_size, generator)
        return center_crop(x, self.config.crop_size)

    def encode(
        self,
        images: Mapping[str, ArrayLike],
        proprio: ArrayLike,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """One observation per row → z.

        Args:
            images: ``{cam: (B, H, W, 3)}`` uint8 (0..255) or float (0..1), for every camera in
                ``config.cameras``; (H, W) = ``config.image_size``.
            proprio: ``(B, 10)`` raw proprioception (``aba_proto.spaces`` layout, metres).
            generator: RNG for the random crop (training mode only; eval uses a center crop).

        Returns:
            ``(B, D)`` float32 embeddings, D = ``config.embed_dim``.
        """
        dev = self.device
        q = _tensor(proprio, dev).float()
        if q.ndim != 2 or q.shape[-1] != self.config.proprio_dim:
            raise ValueError(f"proprio must be (B, {self.config.proprio_dim}), got {tuple(q.shape)}")
        missing = [cam for cam in self.config.cameras if cam not in images]
        if missing:
            raise ValueError(f"images lack camera(s) {missing}; expected {list(self.config.cameras)}")
        feats = []
        for cam in self.config.cameras:
            img = _tensor(images[cam], dev)
            if img.ndim != 4 or tuple(img.shape[1:3]) != self.config.image_size or img.shape[0] != q.shape[0]:
                raise ValueError(
                    f"images[{cam!r}] must be (B={q.shape[0]}, {self.config.image_size[0]}, "
                    f"{self.config.image_size[1]}, 3), got {tuple(img.shape)}"
                )
            x = self._crop(to_float_nchw(img), generator)
            feats.append(self.encoders[cam](x))
        feats.append(self.proprio_normalizer.normalize(q))
        return torch.cat(feats, dim=-1)

    def encode_history(
        self,
        images: Mapping[str, ArrayLike],
        proprio: ArrayLike,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """``images {cam: (B, To, H, W, 3)}``, ``proprio (B, To, 10)`` → ``z_hist (B, To, D)``."""
        q = _tensor(proprio, self.device)
        if q.ndim != 3:
            raise ValueError(
                f"proprio history must be (B, To, {self.config.proprio_dim}), got {tuple(q.shape)}"
            )
        b, to = q.shape[:2]
        flat = {}
        for cam in self.config.cameras:
            if cam not in images:
                raise ValueError(f"images lack camera {cam!r}; expected {list(self.config.cameras)}")
            img = _tensor(images[cam], self.device)
            if img.ndim != 5 or tuple(img.shape[:2]) != (b, to):
                raise ValueError(f"images[{cam!r}] must be (B={b}, To={to}, H, W, 3), got {tuple(img.shape)}")
            flat[cam] = img.reshape(b * to, *img.shape[2:])
        z = self.encode(flat, q.reshape(b * to, -1), generator=generator)
        return z.reshape(b, to, -1)

    # --- action generation -------------------------------------------------------------------
    @torch.no_grad()
    def act_from_embeddings(
        self,
        z_hist: ArrayLike,
        generator: torch.Generator | None = None,
        num_inference_steps: int | None = None,
        noise: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Sample action chunks by DDIM from embedding histories (one forward pass per step).

        Args:
            z_hist: ``(B, To, D)`` embeddings, oldest first (``(To, D)`` is treated as B = 1).
            generator: torch RNG for the initial noise; same seed → same actions.
            num_inference_steps: DDIM steps (default ``config.num_inference_steps``).
            noise: optional initial noise ``(B, Tp, 10)`` (normalised action space); overrides
                ``generator``. Sharing it across rows makes plans of different histories comparable.

        Returns:
            ``(B, Tp, 10)`` float32 absolute actions (unnormalised); execute ``[:, config.action_slice]``.
        """
        c = self.config
        z = _tensor(z_hist, self.device).float()
        if z.ndim == 2:
            z = z[None]
        if z.ndim != 3 or z.shape[1:] != (c.obs_horizon, c.embed_dim):
            raise ValueError(f"z_hist must be (B, {c.obs_horizon}, {c.embed_dim}), got {tuple(z.shape)}")
        sched = self.inference_scheduler  # DDIM's step() is stateless: safe across threads
        steps = num_inference_steps or c.num_inference_steps
        if steps != sched.num_inference_steps:  # a private copy, so the shared one never changes
            sched = DDIMScheduler.from_config(sched.config)
            sched.set_timesteps(steps)
        cond = z.reshape(z.shape[0], -1)
        shape = (z.shape[0], c.pred_horizon, c.action_dim)
        if noise is None:
            noise_device = generator.device if generator is not None else self.device
            noise = torch.randn(shape, generator=generator, device=noise_device)
        elif tuple(noise.shape) != shape:
            raise ValueError(f"noise must be {shape}, got {tuple(noise.shape)}")
        x = noise.to(self.device, torch.float32)
        for t in sched.timesteps:
            out = self.unet(x, t.to(self.device), cond)
            x = sched.step(out, t, x).prev_sample
        return self.action_normalizer.unnormalize(x)

    @torch.no_grad()
    def act(
        self,
        images: Mapping[str, ArrayLike],
        proprio: ArrayLike,
        generator: torch.Generator | None = None,
        num_inference_steps: int | None = None,
    ) -> torch.Tensor:
        """``images {cam: (B, To, H, W, 3)}``, ``proprio (B, To, 10)`` → actions ``(B, Tp, 10)``."""
        z = self.encode_history(images, proprio)
        return self.act_from_embeddings(z, generator=generator, num_inference_steps=num_inference_steps)

    # --- training ----------------------------------------------------------------------------
    def compute_loss(
        self, batch: Mapping[str, object], generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """Denoising loss on a batch from :class:`services.policy.dataset.ReplayDataset`.

        ``batch = {"images": {cam: (B, To, H, W, 3) uint8}, "proprio": (B, To, 10),
        "action": (B, Tp, 10)}`` → scalar MSE between predicted and true ε (or x0 / v).
        """
        c = self.config
        z = self.encode_history(batch["images"], batch["proprio"], generator=generator)  # type: ignore[arg-type]
        cond = z.reshape(z.shape[0], -1)
        a0 = self.action_normalizer.normalize(_tensor(batch["action"], self.device).float())  # type: ignore[arg-type]
        b = a0.shape[0]
        noise = torch.randn(a0.shape, generator=generator).to(self.device)
        t = torch.randint(0, c.num_train_timesteps, (b,), generator=generator).to(self.device)
        noisy = self.train_scheduler.add_noise(a0, noise, t)
        pred = self.unet(noisy, t, cond)
        if c.prediction_type == "epsilon":
            target = noise
        elif c.prediction_type == "sample":
            target = a0
        else:
            target = self.train_scheduler.get_velocity(a0, noise, t)
        return F.mse_loss(pred, target)
