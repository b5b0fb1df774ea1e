"""The policy's sampling without torch: its seeded initial noise and its DDIM steps, in numpy.

* :func:`torch_randn` draws what ``torch.randn(shape, generator=torch.Generator().manual_seed(seed))``
  draws on the CPU: the same MT19937 stream (seeded with the seed's low 32 bits), 24-bit uniforms,
  and torch's Box–Muller over blocks of 16 (the last block redrawn when the size is not a multiple
  of 16). torch computes log, sin and cos with its own vector approximations, so values agree to
  float rounding (measured ≤ 5e-7), not bit for bit (``tests/unit/test_policy_sampling.py``).
* :class:`Ddim` is diffusers' ``DDIMScheduler`` as the policy configures it (η = 0, ``trailing``
  timestep spacing, ``set_alpha_to_one``, a squared-cosine β schedule, ``sample`` or ``epsilon``
  prediction, optional clipping of x₀ to [-1, 1]), in float32.

Shapes: noise ``(B, Tp, A)``; a DDIM step takes and returns ``(B, Tp, A)`` float32.
"""

from __future__ import annotations

import math

import numpy as np

_BLOCK = 16  # torch's Box–Muller block: uniforms [0, 8) are u1, [8, 16) are u2


def torch_randn(shape: tuple[int, ...], seed: int) -> np.ndarray:
    """Standard normal float32 noise of ``shape`` (≥ 16 elements: torch's vectorised path), as
    torch's CPU generator seeded with ``seed`` draws it."""
    n = int(np.prod(shape))
    if n < _BLOCK:
        raise ValueError(f"torch_randn: {n} elements; torch's scalar path (< 16) is not reproduced")
    bits = np.random.MT19937(0)
    bits._legacy_seeding(int(seed) & 0xFFFF_FFFF)  # init_genrand, as torch's mt19937 seeds itself

    def uniforms(k: int) -> np.ndarray:  # torch's uniform_real_distribution<float>: 24 random bits
        raw = bits.random_raw(k).astype(np.uint64) & np.uint64((1 << 24) - 1)
        return (raw.astype(np.float64) * 2.0 ** -24).astype(np.float32)

    out = uniforms(n)
    whole = n - n % _BLOCK
    out[:whole] = _box_muller(out[:whole].reshape(-1, _BLOCK)).reshape(-1)
    if n % _BLOCK:
        out[n - _BLOCK:] = _box_muller(uniforms(_BLOCK)[None])[0]
    return out.reshape(shape)


def _box_muller(u: np.ndarray) -> np.ndarray:
    """(N, 16) uniforms in [0, 1) → (N, 16) normals: radius·cos θ into the first 8, radius·sin θ after."""
    radius = np.sqrt(np.float32(-2.0) * np.log(np.float32(1.0) - u[:, :8]))
    theta = np.float32(2.0 * math.pi) * u[:, 8:]
    return np.concatenate([radius * np.cos(theta), radius * np.sin(theta)], axis=1).astype(np.float32)


def _squaredcos_betas(n: int, max_beta: float = 0.999) -> np.ndarray:
    """diffusers' ``betas_for_alpha_bar`` with the cosine ᾱ(t) (``squaredcos_cap_v2``)."""
    def alpha_bar(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    return np.array([min(1 - alpha_bar((i + 1) / n) / alpha_bar(i / n), max_beta) for i in range(n)], np.float32)


class Ddim:
    """DDIM sampling steps (η = 0) over ``num_train_timesteps`` with ``num_inference_steps``."""

    def __init__(self, num_train_timesteps: int, num_inference_steps: int, beta_schedule: str = "squaredcos_cap_v2",
                 prediction_type: str = "sample", clip_sample: bool = True) -> None:
        if beta_schedule != "squaredcos_cap_v2":
            raise ValueError(f"beta_schedule {beta_schedule!r}: only squaredcos_cap_v2 is served without torch")
        if prediction_type not in ("sample", "epsilon"):
            raise ValueError(f"prediction_type {prediction_type!r}: only sample and epsilon are served without torch")
        self.prediction_type, self.clip_sample = prediction_type, clip_sample
        self.num_train_timesteps, self.num_inference_steps = num_train_timesteps, num_inference_steps
        self.alphas_cumprod = np.cumprod(np.float32(1.0) - _squaredcos_betas(num_train_timesteps), dtype=np.float32)
        ratio = num_train_timesteps / num_inference_steps  # "trailing" spacing
        self.timesteps = np.round(np.arange(num_train_timesteps, 0, -ratio)).astype(np.int64) - 1

    def step(self, model_output: np.ndarray, t: int, sample: np.ndarray) -> np.ndarray:
        """x_t → x_{t-1} given the network's output at ``t``."""
        prev = t - self.num_train_timesteps // self.num_inference_steps
        a_t = self.alphas_cumprod[t]
        a_prev = self.alphas_cumprod[prev] if prev >= 0 else np.float32(1.0)  # set_alpha_to_one
        b_t = np.float32(1.0) - a_t
        if self.prediction_type == "sample":
            x0 = model_output
            eps = (sample - a_t ** np.float32(0.5) * x0) / b_t ** np.float32(0.5)
        else:
            eps = model_output
            x0 = (sample - b_t ** np.float32(0.5) * eps) / a_t ** np.float32(0.5)
        if self.clip_sample:
            x0 = np.clip(x0, -1.0, 1.0)
        out = a_prev ** np.float32(0.5) * x0 + (np.float32(1.0) - a_prev) ** np.float32(0.5) * eps
        return out.astype(np.float32)
