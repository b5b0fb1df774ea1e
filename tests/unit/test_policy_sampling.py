"""The policy's sampling without torch draws torch's noise and takes diffusers' DDIM steps, to
float rounding, for the seeds and shapes the policy uses (a single plan and a K-means batch)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from diffusers import DDIMScheduler

from services.policy.sampling import Ddim, torch_randn

SEEDS = [0, 1, 7, 1234, 1235, 2**31 - 1, 2**32 + 5, 0x7FFF_FFFF_FFFF_FFFF]


@pytest.mark.parametrize("shape", [(1, 16, 10), (8, 16, 10), (1, 17), (3, 7, 3), (16,)])
def test_the_noise_is_torchs_for_a_seed(shape: tuple[int, ...]) -> None:
    for seed in SEEDS:
        ref = torch.randn(shape, generator=torch.Generator().manual_seed(seed)).numpy()
        got = torch_randn(shape, seed)
        assert got.dtype == np.float32 and got.shape == shape
        assert float(np.abs(ref - got).max()) <= 2e-6, (seed, shape)
    assert float(np.abs(torch_randn((1, 16, 10), 1) - torch_randn((1, 16, 10), 2)).max()) > 0.5  # the seed matters


def test_fewer_than_16_values_are_refused_not_guessed() -> None:
    with pytest.raises(ValueError, match="scalar path"):
        torch_randn((3, 5), 0)


@pytest.mark.parametrize(("prediction", "clip"), [("sample", True), ("sample", False), ("epsilon", True)])
def test_ddim_takes_diffusers_steps(prediction: str, clip: bool) -> None:
    ref = DDIMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=clip,
                        prediction_type=prediction, set_alpha_to_one=True, timestep_spacing="trailing")
    ref.set_timesteps(8)
    ddim = Ddim(100, 8, "squaredcos_cap_v2", prediction, clip)
    assert list(ddim.timesteps) == [int(t) for t in ref.timesteps]
    rng = np.random.default_rng(0)
    x = rng.standard_normal((4, 16, 10)).astype(np.float32)
    xt = torch.from_numpy(x.copy())
    for t in ddim.timesteps:
        out = rng.standard_normal(x.shape).astype(np.float32)
        xt = ref.step(torch.from_numpy(out), torch.tensor(t), xt).prev_sample
        x = ddim.step(out, int(t), x)
        assert float(np.abs(xt.numpy() - x).max()) <= 1e-5


def test_ddim_refuses_what_it_does_not_reproduce() -> None:
    with pytest.raises(ValueError, match="beta_schedule"):
        Ddim(100, 8, "linear")
    with pytest.raises(ValueError, match="prediction_type"):
        Ddim(100, 8, prediction_type="v_prediction")
