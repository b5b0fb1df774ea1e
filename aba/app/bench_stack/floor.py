"""The floor under the loop's transport: an empty query to another process on the same hub,
answered at once on Zenoh's callback thread — no project code, no payload, no work.

Measured back to back and after an idle pause like the loop's (the controller waits while the
sim renders a chunk, then its queries wake processes that slept meanwhile). A loop whose chunk
makes N dependent exchanges over S control steps cannot carry less transport than
N × (this round trip) / S per control step, whatever its services do.

``python -m aba.app.bench_stack.floor ENDPOINT KEY``: the echo process (one line ``ready`` on
stdout once it answers; it ends when its stdin closes).
"""

from __future__ import annotations

import subprocess
import sys
import time
from typing import Any

import numpy as np

#: idle pauses before each query (s): none, and about one nominal chunk of sim steps
GAPS_S = (0.0, 0.04)


def serve(endpoint: str, key: str) -> None:
    """The echo side: answer every query on ``key`` with an empty reply until stdin closes."""
    from aba.runtime.transport import client_config, open_session

    session = open_session(client_config(endpoint))

    def answer(query: Any) -> None:
        with query:
            query.reply(query.key_expr, b"")

    queryable = session.declare_queryable(key, answer)
    sys.stdout.write("ready\n")
    sys.stdout.flush()
    sys.stdin.read()
    queryable.undeclare()
    session.close()


class Echo:
    """The echo process, started on ``endpoint`` (a context manager: ended on exit, by its pid)."""

    def __init__(self, endpoint: str, key: str) -> None:
        self.key = key
        self.proc = subprocess.Popen([sys.executable, "-m", "aba.app.bench_stack.floor", endpoint, key],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout is not None
        if self.proc.stdout.readline().strip() != "ready":
            raise RuntimeError(f"the echo process ended (exit {self.proc.wait(30)}); see its stderr above")

    def __enter__(self) -> Echo:
        return self

    def __exit__(self, *_exc: object) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.close()  # type: ignore[union-attr]
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)


def round_trips(session: Any, key: str, n: int = 200, gaps: tuple[float, ...] = GAPS_S,
                warmup: int = 10) -> dict[str, dict[str, float]]:
    """Round trips (ms) of an empty query on ``key``: p50/p99 over ``n`` after ``warmup``, per idle
    pause before each query (``"gap_<ms>ms"``)."""
    deadline = time.monotonic() + 10.0  # "ready" can come before the hub has the queryable's declaration
    while not [r for r in session.get(key, timeout=1.0) if r.ok is not None]:
        if time.monotonic() > deadline:
            raise RuntimeError(f"the echo on {key} did not answer within 10 s")
        time.sleep(0.05)
    out = {}
    for gap in gaps:
        times = []
        for i in range(warmup + n):
            if gap:
                time.sleep(gap)
            t0 = time.perf_counter()
            got = [r for r in session.get(key, timeout=5.0) if r.ok is not None]
            ms = (time.perf_counter() - t0) * 1e3
            if not got:
                raise RuntimeError(f"the echo on {key} did not answer")
            if i >= warmup:
                times.append(ms)
        a = np.asarray(times)
        out[f"gap_{round(gap * 1e3)}ms"] = {"p50": round(float(np.percentile(a, 50)), 3),
                                            "p99": round(float(np.percentile(a, 99)), 3), "n": n}
    return out


if __name__ == "__main__":
    serve(sys.argv[1], sys.argv[2])
