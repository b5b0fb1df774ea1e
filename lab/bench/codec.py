"""Micro-benchmark of the wire codec: encode and decode µs per message class (prints JSON).

``aba bench codec [--out docs/results/bench-codec.json] [--repeat 31] [--number 200]``

Per class: the median (and the min) over ``repeat`` timeit runs of ``number`` calls each, in µs per
call, of :func:`aba_proto.encode` and of :func:`aba_proto.decode` with the class expected, as every
client and service calls it.
"""

from __future__ import annotations

import os
import platform
import statistics
import sys
import timeit
from typing import Any

import numpy as np

from aba_proto import codec
from aba_proto.messages import ActionChunk, Embedding, MatchReply, Observation, OODVerdict


def sample_messages() -> list[codec.Message]:
    """One realistic message of each benchmarked class (small ones first)."""
    rng = np.random.default_rng(0)
    k = 16
    return [
        OODVerdict("ep-0001", 42, score=0.71, threshold=0.9, is_ood=True, nearest_traj=4, nearest_step=10),
        MatchReply(
            "req-0001", "matcher-0", traj_ids=np.arange(k, dtype=np.int32), steps=np.arange(k, dtype=np.int32),
            scores=rng.random(k, dtype=np.float32), mode_labels=np.zeros(k, np.int32),
            proprio_dist=rng.random(k, dtype=np.float32), top_m=5, entropy=0.4,
            z_hat=rng.random((2, 64), dtype=np.float32), labels=["doritos", "mms"],
            timings_ms={"seg": 1.5, "match": 0.7},
        ),
        Embedding("ep-0001", 42, z=rng.random(256, dtype=np.float32), task="sweep-trash"),
        ActionChunk("ep-0001", 42, actions=rng.random((16, 10), dtype=np.float32), n_execute=8, source="policy"),
        Observation(
            "ep-0001", 42, 4.2, proprio=rng.random(10, dtype=np.float32),
            images={c: rng.integers(0, 255, (96, 128, 3), dtype=np.uint8) for c in ("front", "wrist")},
            segmentation={"front": rng.integers(0, 5, (96, 128), dtype=np.uint8)},
            task="sweep-trash", condition="doritos",
        ),
    ]


def _us(fn: Any, number: int, repeat: int) -> tuple[float, float]:
    """(median, min) over ``repeat`` runs, µs per call."""
    runs = timeit.repeat(fn, number=number, repeat=repeat)
    return round(statistics.median(runs) / number * 1e6, 3), round(min(runs) / number * 1e6, 3)


def run(repeat: int = 31, number: int = 200) -> dict[str, Any]:
    per_class: dict[str, Any] = {}
    for msg in sample_messages():
        data = msg.encode()
        row: dict[str, Any] = {"bytes": len(data)}
        for key, fn in (("encode", msg.encode), ("decode", lambda d=data, c=type(msg): codec.decode(d, c))):
            row[f"{key}_us"], row[f"{key}_min_us"] = _us(fn, number, repeat)
        per_class[type(msg).TYPE] = row
    return {
        "what": "aba_proto codec: µs per call, median (and min) of `repeat` timeit runs of `number` calls; "
                "decode with the class expected, as clients and services call it",
        "repeat": repeat,
        "number": number,
        "python": sys.version.split()[0],
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "load_avg_1m": round(os.getloadavg()[0], 2),
        "classes": per_class,
    }
