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

import logging
import os
from pathlib import Path
from typing import Any

import torch
from torch import nn

from .exported import default_folder, write_manifest
from .networks import RUNTIME_OF_BACKEND, RUNTIMES, NetworkSession, available

log = logging.getLogger(__name__)
__all__ = ["ACTION_TOLERANCE", "RUNTIMES", "RUNTIME_OF_BACKEND", "accelerate", "available", "default_folder", "export"]

#: the largest difference (normalised-action units, and metres after unnormalising) allowed
#: between torch's and ONNX Runtime's actions for the same embeddings and noise
ACTION_TOLERANCE = 1e-4


class _Session(nn.Module):
    """A module whose forward runs an exported model (:class:`.networks.NetworkSession`) on torch
    tensors; thread-safe as that is."""

    def __init__(self, path: Path, inputs: list[str], threads: int, runtime: str = "onnxruntime") -> None:
        super().__init__()
        self.net = NetworkSession(path, inputs, threads, runtime)
        # an empty CPU parameter: the policy finds its device from its parameters, and with every
        # module swapped it would have none (the runtimes run on the CPU)
        self.anchor = nn.Parameter(torch.zeros(0), requires_grad=False)

    def forward(self, *args: Any) -> torch.Tensor:
        return torch.from_numpy(self.net(*(torch.as_tensor(a).detach().cpu().numpy() for a in args)))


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


def _checked_sessions(policy: Any, folder: Path, runtime: str, threads: int) -> dict[str, _Session]:
    """Export the U-Net and each camera's encoder into ``folder`` (those not there yet) and run
    each on ``runtime`` against torch on a random input: ``{"unet" | "encoder-<cam>": session}``;
    RuntimeError names the first that differs by more than :data:`ACTION_TOLERANCE`."""
    c = policy.config
    folder.mkdir(parents=True, exist_ok=True)
    g = torch.Generator().manual_seed(0)
    out: dict[str, _Session] = {}
    with torch.inference_mode(False), torch.no_grad():
        x = torch.randn(2, c.pred_horizon, c.action_dim, generator=g)
        t = torch.tensor(10, dtype=torch.float32)
        cond = torch.randn(2, c.obs_horizon * c.embed_dim, generator=g)
        unet_path = folder / "unet.onnx"
        if not unet_path.is_file():
            _export(policy.unet, (x, t, cond), ["x", "t", "cond"], {"x": {0: "b"}, "cond": {0: "b"}, "out": {0: "b"}},
                    unet_path)
        out["unet"] = _Session(unet_path, ["x", "t", "cond"], threads, runtime)
        _same(policy.unet(x, t, cond), out["unet"](x, t, cond), "the U-Net", runtime)
        for cam in c.cameras:
            h, w = policy._crop(torch.zeros(1, 3, *c.image_size), None).shape[-2:]
            img = torch.rand(2, 3, h, w, generator=g)
            enc_path = folder / f"encoder-{cam}.onnx"
            if not enc_path.is_file():
                _export(policy.encoders[cam], (img,), ["image"], {"image": {0: "b"}, "out": {0: "b"}}, enc_path)
            out[f"encoder-{cam}"] = _Session(enc_path, ["image"], threads, runtime)
            _same(policy.encoders[cam](img), out[f"encoder-{cam}"](img), f"the {cam} encoder", runtime)
    return out


def accelerate(policy: Any, model_sha256: str, threads: int = 1, cache: Path | None = None,
               runtime: str = "onnxruntime") -> Path:
    """Route ``policy``'s U-Net and encoders through ``runtime`` (one of :data:`RUNTIMES`, see the
    module docstring); the folder of the exported models. Checks each exported model against torch
    on a random input first (a mismatch raises ``RuntimeError`` and leaves the policy as it was)."""
    if runtime not in RUNTIMES:
        raise ValueError(f"runtime must be one of {', '.join(RUNTIMES)}, not {runtime!r}")
    folder = default_folder(model_sha256, cache)
    sessions = _checked_sessions(policy, folder, runtime, threads)
    policy.unet = sessions["unet"]
    for cam in policy.config.cameras:
        policy.encoders[cam] = sessions[f"encoder-{cam}"]
    log.info("policy inference through %s (%d thread(s)), models in %s", runtime, threads, folder)
    return folder


def export(policy: Any, model_sha256: str, folder: Path, runtimes: tuple[str, ...] | None = None) -> Path:
    """Export ``policy``'s networks into ``folder`` for serving without torch (:mod:`.exported`):
    each checked against torch on every installed runtime of ``runtimes``, then ``manifest.json``
    (the model's sha256, each file's sha256, the runtimes checked); the manifest's path."""
    installed = [r for r in (runtimes or RUNTIMES) if available(r)]
    if not installed:
        raise RuntimeError(f"none of {', '.join(runtimes or RUNTIMES)} is installed: nothing to check the export on")
    checked, failed = [], {}
    for runtime in installed:
        try:
            _checked_sessions(policy, folder, runtime, threads=1)
            checked.append(runtime)
        except RuntimeError as exc:
            failed[runtime] = str(exc)
    if not checked:
        raise RuntimeError("; ".join(failed.values()))
    return write_manifest(folder, model_sha256, policy.config.cameras, checked, failed)


def _same(ref: torch.Tensor, got: torch.Tensor, what: str, runtime: str, tol: float = 1e-4) -> None:
    diff = float((ref.float() - got.float()).abs().max())
    if diff > tol:
        raise RuntimeError(f"{what} on {runtime} differs from torch's by {diff:.2e} (> {tol:g}): not used")
