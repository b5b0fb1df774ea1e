"""The policy through ONNX Runtime and through OpenVINO gives torch's embeddings and actions within
the stated tolerance, for one history and for a batch (the K-means plan batch stays one call), also
from several threads at once (the service's pool), when its modules are swapped into the torch
policy; a check that fails leaves the policy on torch; the runtime's backend choice and its
fallback."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
import torch

from services.policy import onnx_inference
from services.policy.checkpoint import load_policy
from services.policy.onnx_inference import ACTION_TOLERANCE, accelerate
from services.policy.runtime import PolicyRuntime

from ..conftest import CKPT

pytestmark = pytest.mark.skipif(not onnx_inference.available(), reason="onnxruntime is not installed")
RUNTIMES = [pytest.param(r, marks=pytest.mark.skipif(not onnx_inference.available(r), reason=f"{r} is not installed"))
            for r in onnx_inference.RUNTIMES]


@pytest.mark.parametrize("runtime", RUNTIMES)
def test_the_runtime_gives_torchs_embeddings_and_actions(tmp_path: Path, runtime: str) -> None:
    torch.set_num_threads(1)
    ref, info = load_policy(CKPT / "object-in-cup")
    fast, _ = load_policy(CKPT / "object-in-cup")
    accelerate(fast, info.model_sha256, cache=tmp_path, runtime=runtime)
    assert (tmp_path / "onnx").is_dir() and type(fast.unet).__name__ == "_Session"
    c = ref.config
    g = torch.Generator().manual_seed(7)
    images = {cam: torch.randint(0, 256, (3, c.obs_horizon, *c.image_size, 3), generator=g, dtype=torch.uint8)
              for cam in c.cameras}
    proprio = torch.rand(3, c.obs_horizon, c.proprio_dim, generator=g)
    with torch.inference_mode():
        z_ref, z_fast = ref.encode_history(images, proprio), fast.encode_history(images, proprio)
        assert float((z_ref - z_fast).abs().max()) <= ACTION_TOLERANCE
        for batch in (1, 8):  # one history, and a plan batch in one call
            z = z_ref[:1].expand(batch, -1, -1) + 0.01 * torch.randn(batch, *z_ref.shape[1:], generator=g)
            a_ref = ref.act_from_embeddings(z, generator=torch.Generator().manual_seed(3))
            a_fast = fast.act_from_embeddings(z, generator=torch.Generator().manual_seed(3))
            assert a_fast.shape == (batch, c.pred_horizon, c.action_dim)
            assert float((a_ref - a_fast).abs().max()) <= ACTION_TOLERANCE
        # from four threads at once, as the service's pool calls it: each gets its own answer
        zs = [z_ref[:1] + 0.01 * i for i in range(4)]
        want = [ref.act_from_embeddings(z, generator=torch.Generator().manual_seed(i)) for i, z in enumerate(zs)]
        with ThreadPoolExecutor(4) as pool:
            got = list(pool.map(lambda i: fast.act_from_embeddings(zs[i], generator=torch.Generator().manual_seed(i)),
                                range(4)))
        assert all(float((w - g).abs().max()) <= ACTION_TOLERANCE for w, g in zip(want, got, strict=True))


@pytest.mark.parametrize("runtime", RUNTIMES)
def test_a_model_that_disagrees_with_torch_is_not_used(tmp_path: Path, runtime: str) -> None:
    _, info = load_policy(CKPT / "object-in-cup")
    other, other_info = load_policy(CKPT / "sweep-trash")
    accelerate(other, other_info.model_sha256, cache=tmp_path)  # sweep-trash's exported networks …
    policy, _ = load_policy(CKPT / "object-in-cup")
    folder = tmp_path / "onnx" / info.model_sha256[:24]
    folder.mkdir(parents=True)
    for f in (tmp_path / "onnx" / other_info.model_sha256[:24]).glob("*.onnx"):  # … planted as object-in-cup's
        (folder / f.name).write_bytes(f.read_bytes())
    unet = policy.unet
    with pytest.raises(RuntimeError, match=f"the U-Net on {runtime} differs from torch"):
        accelerate(policy, info.model_sha256, cache=tmp_path, runtime=runtime)
    assert policy.unet is unet  # left on torch


def test_the_runtime_says_which_backend_a_task_runs_on(monkeypatch: pytest.MonkeyPatch) -> None:
    from services.policy import networks

    with pytest.raises(ValueError, match="inference must be one of"):
        PolicyRuntime(CKPT, inference="tensorrt")
    with pytest.raises(ValueError, match="runtime must be one of"):
        onnx_inference.available("tensorrt")
    torch_rt = PolicyRuntime(CKPT, inference="torch")
    torch_rt.get("object-in-cup")
    assert torch_rt.backend("object-in-cup") == "torch"
    default = PolicyRuntime(CKPT)  # the fastest installed: OpenVINO
    default.get("object-in-cup")
    assert default.backend("object-in-cup") == ("openvino" if onnx_inference.available("openvino") else "onnx")
    # OpenVINO missing: the next backend, ONNX Runtime (a failed check: test_policy_exported)
    real = networks.available
    monkeypatch.setattr(networks, "available", lambda runtime="onnxruntime": runtime != "openvino" and real(runtime))
    fallback = PolicyRuntime(CKPT, inference="openvino")
    fallback.get("object-in-cup")
    assert fallback.backend("object-in-cup") == "onnx"
