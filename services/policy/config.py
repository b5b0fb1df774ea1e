"""Typed, validated configuration of the diffusion policy (no torch import here).

``PolicyConfig`` holds everything needed to rebuild the network and the training recipe. It is
frozen, validated in ``__post_init__`` (a bad value raises ``ValueError`` naming the field), and
round-trips through JSON via :meth:`PolicyConfig.to_dict` / :meth:`PolicyConfig.from_dict`.

Time convention (diffusion_policy's): a training sample is a window of ``pred_horizon`` steps
that starts at the *oldest* observation of the history. With current time ``t``, the policy sees
observations ``o[t-To+1 .. t]`` and predicts actions ``a[t-To+1 .. t-To+Tp]``; the actions to
execute are ``a[t .. t+Ta-1]``, i.e. rows ``[To-1, To-1+Ta)`` of the predicted chunk
(:attr:`PolicyConfig.action_slice`).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Any

from aba_proto.spaces import ACTION_DIM, PROPRIO_DIM

BETA_SCHEDULES = ("linear", "scaled_linear", "squaredcos_cap_v2")
PREDICTION_TYPES = ("epsilon", "sample", "v_prediction")


def _pair(value: Any, name: str) -> tuple[int, int]:
    """Accept ``n`` or ``(h, w)`` and return ``(h, w)`` as ints."""
    if isinstance(value, int) and not isinstance(value, bool):
        return (value, value)
    if isinstance(value, list | tuple) and len(value) == 2 and all(isinstance(v, int) for v in value):
        return (int(value[0]), int(value[1]))
    raise ValueError(f"PolicyConfig.{name} must be an int or a pair (h, w) of ints, got {value!r}")


@dataclass(frozen=True)
class PolicyConfig:
    """Architecture and training recipe of :class:`services.policy.model.DiffusionPolicy`.

    Observation embedding: ``z = E(o) = concat(f_cam for cam in cameras, normalised proprio)``
    with ``f_cam`` of size ``camera_feature_dim``, so ``embed_dim = len(cameras) *
    camera_feature_dim + proprio_dim`` (138 with the defaults).
    """

    # --- observation / action layout -------------------------------------------------------
    obs_horizon: int = 2
    """To: number of past observations (current included) the policy conditions on."""
    pred_horizon: int = 16
    """Tp: number of actions predicted per chunk."""
    action_horizon: int = 8
    """Ta: number of predicted actions meant to be executed before re-planning."""
    cameras: tuple[str, ...] = ("front", "wrist")
    image_size: tuple[int, int] = (96, 96)
    """(H, W) of the input images in pixels; an int means square."""
    crop_size: tuple[int, int] = (84, 84)
    """(H, W) of the random (train) / center (eval) crop fed to the encoder."""
    action_dim: int = ACTION_DIM
    proprio_dim: int = PROPRIO_DIM

    # --- image encoder (per camera, ResNet-style, GroupNorm, spatial softmax) -------------
    encoder_stem_width: int = 16
    encoder_widths: tuple[int, ...] = (32, 64, 128)
    """Channels of the residual stages; each stage after the first halves the resolution."""
    num_keypoints: int = 32
    """Spatial-softmax keypoints per camera (2 coordinates each)."""
    camera_feature_dim: int = 64
    """Size of one camera's feature in z."""

    # --- conditional 1-D U-Net -------------------------------------------------------------
    unet_dims: tuple[int, ...] = (64, 128, 256)
    unet_kernel_size: int = 5
    unet_n_groups: int = 8
    step_embed_dim: int = 64

    # --- diffusion ---------------------------------------------------------------------------
    num_train_timesteps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    prediction_type: str = "sample"
    """What the U-Net predicts: "sample" (x0, which learns the conditioning sooner than "epsilon"),
    "epsilon" (diffusion_policy's default) or "v_prediction"."""
    num_inference_steps: int = 8
    """DDIM steps at inference (timestep_spacing='trailing')."""
    clip_sample: bool = True

    # --- optimisation ------------------------------------------------------------------------
    batch_size: int = 64
    lr: float = 3e-4
    weight_decay: float = 1e-6
    betas: tuple[float, float] = (0.95, 0.999)
    warmup_steps: int = 500
    grad_clip_norm: float = 1.0
    """Max global gradient norm; 0 disables clipping."""
    ema_power: float = 0.75
    ema_inv_gamma: float = 1.0
    ema_max_decay: float = 0.9999

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "image_size", _pair(self.image_size, "image_size"))
        set_(self, "crop_size", _pair(self.crop_size, "crop_size"))
        for name in ("cameras", "encoder_widths", "unet_dims", "betas"):
            value = getattr(self, name)
            if isinstance(value, str) or not isinstance(value, list | tuple):
                raise ValueError(f"PolicyConfig.{name} must be a sequence, got {value!r}")
            set_(self, name, tuple(value))
        self._validate()

    def _validate(self) -> None:
        def need(cond: bool, msg: str) -> None:
            if not cond:
                raise ValueError(f"PolicyConfig: {msg}")

        ints = [
            "obs_horizon",
            "pred_horizon",
            "action_horizon",
            "action_dim",
            "proprio_dim",
            "encoder_stem_width",
            "num_keypoints",
            "camera_feature_dim",
            "unet_kernel_size",
            "unet_n_groups",
            "step_embed_dim",
            "num_train_timesteps",
            "num_inference_steps",
            "batch_size",
        ]
        for name in ints:
            v = getattr(self, name)
            need(
                isinstance(v, int) and not isinstance(v, bool) and v > 0,
                f"{name} must be a positive int, got {v!r}",
            )
        need(self.warmup_steps >= 0, f"warmup_steps must be >= 0, got {self.warmup_steps}")
        need(
            self.obs_horizon - 1 + self.action_horizon <= self.pred_horizon,
            f"obs_horizon - 1 + action_horizon ({self.obs_horizon - 1 + self.action_horizon}) must be "
            f"<= pred_horizon ({self.pred_horizon})",
        )
        need(len(self.cameras) > 0, "cameras must not be empty")
        need(
            all(isinstance(c, str) and c for c in self.cameras),
            f"cameras must be non-empty strings: {self.cameras}",
        )
        need(len(set(self.cameras)) == len(self.cameras), f"cameras must be unique: {self.cameras}")
        need(min(self.image_size) >= 16, f"image_size must be >= 16 pixels, got {self.image_size}")
        need(
            all(0 < c <= s for c, s in zip(self.crop_size, self.image_size, strict=True)),
            f"crop_size {self.crop_size} must be positive and fit in image_size {self.image_size}",
        )
        need(min(self.crop_size) >= 16, f"crop_size must be >= 16 pixels, got {self.crop_size}")
        need(
            len(self.encoder_widths) > 0 and all(w > 0 for w in self.encoder_widths),
            "encoder_widths must be positive",
        )
        need(len(self.unet_dims) >= 1 and all(d > 0 for d in self.unet_dims), "unet_dims must be positive")
        need(
            all(d % self.unet_n_groups == 0 for d in self.unet_dims),
            f"every unet_dims entry {self.unet_dims} must be divisible by unet_n_groups={self.unet_n_groups}",
        )
        down = 2 ** (len(self.unet_dims) - 1)
        need(
            self.pred_horizon % down == 0,
            f"pred_horizon ({self.pred_horizon}) must be divisible by 2**(len(unet_dims)-1) = {down}",
        )
        need(self.unet_kernel_size % 2 == 1, f"unet_kernel_size must be odd, got {self.unet_kernel_size}")
        need(self.step_embed_dim % 2 == 0, f"step_embed_dim must be even, got {self.step_embed_dim}")
        need(self.beta_schedule in BETA_SCHEDULES, f"beta_schedule must be one of {BETA_SCHEDULES}")
        need(self.prediction_type in PREDICTION_TYPES, f"prediction_type must be one of {PREDICTION_TYPES}")
        need(
            self.num_inference_steps <= self.num_train_timesteps,
            f"num_inference_steps ({self.num_inference_steps}) must be <= num_train_timesteps "
            f"({self.num_train_timesteps})",
        )
        need(self.lr > 0, f"lr must be > 0, got {self.lr}")
        need(self.weight_decay >= 0, f"weight_decay must be >= 0, got {self.weight_decay}")
        need(
            len(self.betas) == 2 and all(0 <= b < 1 for b in self.betas),
            f"betas must be two values in [0, 1): {self.betas}",
        )
        need(self.grad_clip_norm >= 0, f"grad_clip_norm must be >= 0, got {self.grad_clip_norm}")
        need(self.ema_power > 0 and self.ema_inv_gamma > 0, "ema_power and ema_inv_gamma must be > 0")
        need(0 <= self.ema_max_decay < 1, f"ema_max_decay must be in [0, 1), got {self.ema_max_decay}")

    # --- derived quantities ---------------------------------------------------------------------
    @property
    def embed_dim(self) -> int:
        """D, the size of one observation embedding z = E(o)."""
        return len(self.cameras) * self.camera_feature_dim + self.proprio_dim

    @property
    def action_slice(self) -> slice:
        """Rows of a predicted (Tp, A) chunk to execute: ``[To-1, To-1+Ta)``."""
        return slice(self.obs_horizon - 1, self.obs_horizon - 1 + self.action_horizon)

    def replace(self, **changes: Any) -> PolicyConfig:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    # --- (de)serialisation ----------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples become lists)."""
        out = dataclasses.asdict(self)
        return json.loads(json.dumps(out))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PolicyConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError``."""
        if not isinstance(data, dict):
            raise ValueError(f"PolicyConfig.from_dict expects a dict, got {type(data).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"PolicyConfig: unknown field(s) {unknown}")
        return cls(**data)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> PolicyConfig:
        return cls.from_dict(json.loads(text))


def default_crop(image_size: tuple[int, int] | int) -> tuple[int, int]:
    """The crop used for a given image size: 7/8 of each side (96 → 84)."""
    h, w = _pair(image_size, "image_size")
    return (max(16, round(h * 0.875)), max(16, round(w * 0.875)))
