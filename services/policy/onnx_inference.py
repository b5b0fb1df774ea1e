"""Policy inference through an ONNX runtime: the U-Net and the per-camera encoders of a loaded
:class:`~services.policy.model.DiffusionPolicy` exported to ONNX once and run by ``onnxruntime``
(ONNX Runtime) or ``openvino`` (OpenVINO, which compiles the same ONNX files), in place of torch,
for the same outputs.

:func:`accelerate` exports once per checkpoint (cached under ``$ABA_CACHE/onnx/<model
sha256>/``, ~2 s) and swaps ``policy.unet`` and ``policy.encoders[cam]`` for modules that call the
runtime. Everything else (cropping, normalisation, the DDIM scheduler, the noise) stays the
policy's own, so the same seed gives the same actions up to float rounding: measured within
:data:`ACTION_TOLERANCE` of torch's (``tests/unit/test_policy_onnx.py``, both runtimes). Batch
sizes are dynamic: the K-means plan batch of ``act_from_embeddings`` stays one batched call.
Inference only: an accelerated policy is not for training.

``aba bench policy --backend all`` measures the three on one thread, the actions compared;
``docs/results/bench-policy-*.json`` and ``BENCHMARKS.md`` have the numbers.
"""

from __future__ import annotations

import importlib
import logging
import os
import threading
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from aba_runtime.cache import cache_root

log = logging.getLogger(__name__)

#: the largest difference (normalised-action units, and metres after unnormalising) allowed
#: between torch's and ONNX Runtime's actions for the same embeddings and noise
ACTION_TOLERANCE = 1e-4


#: the runtimes that run the exported models (the policy service's ``--inference`` names them
#: ``onnx`` and ``openvino``)
RUNTIMES = ("onnxruntime", "openvino")
#: the policy's inference backend names (``--inference``, ``aba bench policy --backend``) → runtime
RUNTIME_OF_BACKEND = {"onnx": "onnxruntime", "openvino": "openvino"}


def available(runtime: str = "onnxruntime") -> bool:
    """Is ``runtime`` (one of :data:`RUNTIMES`) importable here?"""
    if runtime not in RUNTIMES:
        raise ValueError(f"runtime must be one of {', '.join(RUNTIMES)}, not {runtime!r}")
    try:
        importlib.import_module(runtime)
    except ImportError:
        return False
    return True


class _Session(nn.Module):
    """A module whose forward runs an exported model on ``runtime`` (inputs and output as torch
    tensors). Safe to call from several threads at once (the policy service serves queries on a
    pool): an ONNX Runtime session is, and runs concurrent calls in parallel; OpenVINO gets one infer
    request per calling thread, on one stream of ``threads`` threads, which runs one request at a
    time: concurrent calls of one network queue there. Measured: one stream per core ran two
    threads' calls in parallel, but a single chunk took longer (``aba bench policy``: the idle
    streams' threads compete for the 2 cores), and the closed loop asks for one chunk at a time."""

    def __init__(self, path: Path, inputs: list[str], threads: int, runtime: str = "onnxruntime") -> None:
        super().__init__()
        self.inputs, self.path, self.runtime = inputs, path, runtime
        if runtime == "openvino":
            import openvino as ov

            self.compiled = ov.Core().compile_model(str(path), "CPU", {
                "NUM_STREAMS": 1, "INFERENCE_NUM_THREADS": threads, "PERFORMANCE_HINT": "LATENCY",
                "INFERENCE_PRECISION_HINT": "f32"})  # f32: the same numbers as torch, not bf16's
            self._requests = threading.local()
        else:
            import onnxruntime as ort

            opts = ort.SessionOptions()
            opts.intra_op_num_threads, opts.inter_op_num_threads = threads, 1
            opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
            self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        # an empty CPU parameter: the policy finds its device from its parameters, and with every
        # module swapped it would have none (the runtimes run on the CPU)
        self.anchor = nn.Parameter(torch.zeros(0), requires_grad=False)

    def forward(self, *args: Any) -> torch.Tensor:
        feeds = {name: _c_float32(torch.as_tensor(a).detach().cpu().numpy())
                 for name, a in zip(self.inputs, args, strict=True)}
        if self.runtime == "openvino":
            request = getattr(self._requests, "r", None)
            if request is None:
                request = self._requests.r = self.compiled.create_infer_request()
            return torch.from_numpy(request.infer(feeds)[0])  # a copy (share_outputs=False): ours to keep
        return torch.from_numpy(self.session.run(None, feeds)[0])


def _c_float32(a: np.ndarray) -> np.ndarray:
    """``a`` as C-contiguous float32, its shape kept (``np.ascontiguousarray`` makes a 0-d
    timestep 1-d, which OpenVINO refuses)."""
    return np.ascontiguousarray(a, dtype=np.float32).reshape(a.shape)


def _export(module: nn.Module, args: tuple[torch.Tensor, ...], names: list[str], dynamic: dict[str, dict[int, str]],
            path: Path) -> None:
    """``module`` to ONNX at ``path`` (atomically: a reader never sees half a file)."""
    import warnings

    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the tracer's notes on python scalars; the outputs are compared below
        torch.onnx.export(module, args, str(tmp), input_names=names, output_names=["out"], dynamic_axes=dynamic,
                          opset_version=17, dynamo=False)
    os.replace(tmp, path)


def accelerate(policy: Any, model_sha256: str, threads: int = 1, cache: Path | None = None,
               runtime: str = "onnxruntime") -> Path:
    """Route ``policy``'s U-Net and encoders through ``runtime`` (one of :data:`RUNTIMES`, see the
    module docstring); the folder of the exported models. Checks each exported model against torch
    on a random input first (a mismatch raises ``RuntimeError`` and leaves the policy as it was)."""
    if runtime not in RUNTIMES:
        raise ValueError(f"runtime must be one of {', '.join(RUNTIMES)}, not {runtime!r}")
    c = policy.config
    folder = (cache or cache_root()) / "onnx" / model_sha256[:24]
    folder.mkdir(parents=True, exist_ok=True)
    g = torch.Generator().manual_seed(0)
    swaps: list[tuple[Any, str, nn.Module]] = []
    with torch.inference_mode(False), torch.no_grad():
        x = torch.randn(2, c.pred_horizon, c.action_dim, generator=g)
        t = torch.tensor(10, dtype=torch.float32)
        cond = torch.randn(2, c.obs_horizon * c.embed_dim, generator=g)
        unet_path = folder / "unet.onnx"
        if not unet_path.is_file():
            _export(policy.unet, (x, t, cond), ["x", "t", "cond"], {"x": {0: "b"}, "cond": {0: "b"}, "out": {0: "b"}},
                    unet_path)
        fast = _Session(unet_path, ["x", "t", "cond"], threads, runtime)
        _same(policy.unet(x, t, cond), fast(x, t, cond), "the U-Net", runtime)
        swaps.append((policy, "unet", fast))
        for cam in c.cameras:
            h, w = policy._crop(torch.zeros(1, 3, *c.image_size), None).shape[-2:]
            img = torch.rand(2, 3, h, w, generator=g)
            enc_path = folder / f"encoder-{cam}.onnx"
            if not enc_path.is_file():
                _export(policy.encoders[cam], (img,), ["image"], {"image": {0: "b"}, "out": {0: "b"}}, enc_path)
            fast_enc = _Session(enc_path, ["image"], threads, runtime)
            _same(policy.encoders[cam](img), fast_enc(img), f"the {cam} encoder", runtime)
            swaps.append((policy.encoders, cam, fast_enc))
    for owner, name, module in swaps:
        if isinstance(owner, nn.ModuleDict):
            owner[name] = module
        else:
            setattr(owner, name, module)
    log.info("policy inference through %s (%d thread(s)), models in %s", runtime, threads, folder)
    return folder


def _same(ref: torch.Tensor, got: torch.Tensor, what: str, runtime: str, tol: float = 1e-4) -> None:
    diff = float((ref.float() - got.float()).abs().max())
    if diff > tol:
        raise RuntimeError(f"{what} on {runtime} differs from torch's by {diff:.2e} (> {tol:g}): not used")
