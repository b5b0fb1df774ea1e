"""Inference latency benchmark: one action chunk = encode To observations + DDIM denoising."""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from services.policy.checkpoint import save_checkpoint
from services.policy.config import PolicyConfig
from services.policy.model import DiffusionPolicy
from services.policy.runtime import PolicyRuntime

log = logging.getLogger(__name__)


def _percentiles(seconds: list[float]) -> dict[str, float]:
    ms = np.asarray(seconds) * 1000.0
    return {
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "mean_ms": float(ms.mean()),
    }


def _load_policies(ckpt: str | Path | None, config: PolicyConfig | None, backends: tuple[str, ...],
                   threads: int, scratch: Path) -> dict[str, Any]:
    """One policy per backend, as the policy service serves it (:class:`PolicyRuntime`: torch, or
    the exported networks on ONNX Runtime / OpenVINO without torch): the checkpoint's, or random
    weights (seed 0) saved as a checkpoint in ``scratch``."""
    if ckpt is None:
        torch.manual_seed(0)
        ckpt = save_checkpoint(DiffusionPolicy(config or PolicyConfig()).eval(), scratch / "random-weights",
                               task="random-weights", step=0, dataset_fingerprint="random-weights-seed0")
    ckpt = Path(ckpt)
    from services.policy.checkpoint_info import read_checkpoint_info

    task = read_checkpoint_info(ckpt).task
    policies: dict[str, Any] = {}
    for backend in backends:
        if backend not in ("torch", "onnx", "openvino"):
            raise ValueError(f"unknown backend {backend!r}: torch, onnx or openvino")
        policies[backend], served = PolicyRuntime(ckpt.parent, inference=backend, threads=threads).load_checkpoint(
            ckpt, task)
        if served != backend:
            raise RuntimeError(f"{backend} is not available here (the service would serve {served})")
    return policies


def _inputs(c: PolicyConfig, batch_size: int) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Random camera images and proprioception (seed 0), the same for every backend."""
    rng = np.random.default_rng(0)
    h, w = c.image_size
    images = {cam: rng.integers(0, 256, (batch_size, c.obs_horizon, h, w, 3), dtype=np.uint8) for cam in c.cameras}
    return images, rng.random((batch_size, c.obs_horizon, c.proprio_dim), dtype=np.float32)


_Times = dict[str, tuple[list[float], list[float], list[float]]]


def _time_blocks(policies: dict[str, Any], images: dict[str, np.ndarray], proprio: np.ndarray,
                 warmup: int, iters: int, block: int) -> tuple[_Times, dict[str, dict[int, np.ndarray]]]:
    """(total, encode, denoise) seconds per backend of each timed chunk, and each chunk's actions
    per backend (by iteration, its noise seed)."""
    times: _Times = {b: ([], [], []) for b in policies}
    actions_of: dict[str, dict[int, np.ndarray]] = {b: {} for b in policies}  # per iteration (its seed)
    names = list(policies)
    # blocks of ``block`` consecutive chunks per backend, the backends' order rotating block by block:
    # drift in the machine's load falls on all alike, and each backend runs back to back as in the
    # service (alternating every chunk would time each from caches the other backend just filled)
    for b0 in range(0, warmup + iters, block):
        k = b0 // block
        for backend in names[k % len(names):] + names[: k % len(names)]:
            policy = policies[backend]
            for i in range(b0, min(b0 + block, warmup + iters)):
                t0 = time.perf_counter()
                z = policy.encode_history(images, proprio)
                t1 = time.perf_counter()
                actions = policy.act_from_embeddings(z, seed=i)
                t2 = time.perf_counter()
                actions_of[backend][i] = actions
                if i >= warmup:
                    total, enc, den = times[backend]
                    total.append(t2 - t0)
                    enc.append(t1 - t0)
                    den.append(t2 - t1)
    return times, actions_of


def run_benchmark(
    ckpt: str | Path | None = None,
    iters: int = 100,
    warmup: int = 10,
    batch_size: int = 1,
    num_threads: int | None = None,
    config: PolicyConfig | None = None,
    backends: tuple[str, ...] = ("torch",),
    block: int = 10,
) -> dict[str, Any]:
    """Latency of one action chunk (``encode_history`` + ``act_from_embeddings``) on CPU for the
    checkpoint's DDIM step count, per inference backend (``torch``, ``onnx``: ONNX Runtime,
    ``openvino``: OpenVINO, see :mod:`.onnx_inference`), in one run: blocks of ``block`` chunks
    per backend, interleaved, the same inputs and noise.

    Random weights (default :class:`PolicyConfig`, or ``config``) when ``ckpt`` is None.

    Returns:
        ``{"p50_ms", "p99_ms", "mean_ms", "encode_p50_ms", "denoise_p50_ms", "ddim_steps",
        "batch_size", "threads", "params", "checkpoint", "device", "iters"}`` of the first
        backend (times in milliseconds), and with several backends ``"backends"`` (the same
        numbers per backend), ``"speedup_p50"`` (first / each) and ``"max_action_diff"`` (the
        largest difference of any backend's actions from the first's).
    """
    import tempfile

    from services.policy.train import cpu_count

    threads = num_threads or cpu_count()
    torch.set_num_threads(threads)
    with tempfile.TemporaryDirectory() as scratch:
        policies = _load_policies(ckpt, config, backends, threads, Path(scratch))
    c = next(iter(policies.values())).config
    images, proprio = _inputs(c, batch_size)
    times, actions_of = _time_blocks(policies, images, proprio, warmup, iters, block)
    names = list(policies)
    # the same inputs and seed through each backend: their actions against the first's
    max_diff = max((float(np.abs(a - actions_of[names[0]][i]).max()) for b in names[1:] for i, a in actions_of[b].items()),
                   default=0.0)
    per: dict[str, dict[str, Any]] = {}
    for backend, (total, enc, den) in times.items():
        per[backend] = _percentiles(total)
        per[backend].update(encode_p50_ms=float(np.median(enc) * 1000), denoise_p50_ms=float(np.median(den) * 1000))
    result: dict[str, Any] = dict(per[backends[0]])
    result.update(
        ddim_steps=c.num_inference_steps,
        batch_size=batch_size,
        threads=threads,
        params=policies["torch"].policy.num_parameters() if "torch" in policies else None,
        checkpoint=None if ckpt is None else str(ckpt),
        device="cpu",
        iters=iters,
        backend=backends[0],
    )
    if len(backends) > 1:
        result["backends"] = per
        result["speedup_p50"] = {b: round(per[backends[0]]["p50_ms"] / per[b]["p50_ms"], 3) for b in backends[1:]}
        result["max_action_diff"] = max_diff
        result["block"] = block
    log.info("inference p50 %.1f ms, p99 %.1f ms", result["p50_ms"], result["p99_ms"])
    return result
