"""Inference latency benchmark: one action chunk = encode To observations + DDIM denoising."""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .checkpoint import load_policy
from .config import PolicyConfig
from .model import DiffusionPolicy

log = logging.getLogger(__name__)


def _percentiles(seconds: list[float]) -> dict[str, float]:
    ms = np.asarray(seconds) * 1000.0
    return {
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "mean_ms": float(ms.mean()),
    }


@torch.no_grad()
def run_benchmark(
    ckpt: str | Path | None = None,
    iters: int = 100,
    warmup: int = 10,
    batch_size: int = 1,
    num_threads: int | None = None,
    config: PolicyConfig | None = None,
) -> dict[str, Any]:
    """Latency of ``policy.act`` on CPU for the checkpoint's DDIM step count.

    Random weights (default :class:`PolicyConfig`, or ``config``) when ``ckpt`` is None.

    Returns:
        ``{"p50_ms", "p99_ms", "mean_ms", "encode_p50_ms", "denoise_p50_ms", "ddim_steps",
        "batch_size", "threads", "params", "checkpoint", "device"}`` (times in milliseconds).
    """
    from .train import cpu_count

    torch.set_num_threads(num_threads or cpu_count())
    if ckpt is not None:
        policy, _ = load_policy(ckpt)
    else:
        torch.manual_seed(0)
        policy = DiffusionPolicy(config or PolicyConfig()).eval()
    c = policy.config
    g = torch.Generator().manual_seed(0)
    h, w = c.image_size
    images = {
        cam: torch.randint(0, 256, (batch_size, c.obs_horizon, h, w, 3), generator=g, dtype=torch.uint8)
        for cam in c.cameras
    }
    proprio = torch.rand(batch_size, c.obs_horizon, c.proprio_dim, generator=g)
    total, enc, den = [], [], []
    for i in range(warmup + iters):
        t0 = time.perf_counter()
        z = policy.encode_history(images, proprio)
        t1 = time.perf_counter()
        policy.act_from_embeddings(z, generator=g)
        t2 = time.perf_counter()
        if i >= warmup:
            total.append(t2 - t0)
            enc.append(t1 - t0)
            den.append(t2 - t1)
    result: dict[str, Any] = _percentiles(total)
    result.update(
        encode_p50_ms=float(np.median(enc) * 1000),
        denoise_p50_ms=float(np.median(den) * 1000),
        ddim_steps=c.num_inference_steps,
        batch_size=batch_size,
        threads=torch.get_num_threads(),
        params=policy.num_parameters(),
        checkpoint=None if ckpt is None else str(ckpt),
        device="cpu",
        iters=iters,
    )
    log.info("inference p50 %.1f ms, p99 %.1f ms", result["p50_ms"], result["p99_ms"])
    return result
