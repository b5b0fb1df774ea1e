"""The floor under the loop's transport: exchanges with other processes on the same hub that
run no project code; the first two shapes carry no payload and do no work.

Three shapes, the first two measured back to back and after an idle pause like the loop's (the
controller waits while the sim renders a chunk, then its queries wake processes that slept
meanwhile), the third after that pause:

* **round trip** — an empty query to an echo process, answered at once on Zenoh's callback
  thread. A loop whose chunk makes N dependent exchanges over S control steps cannot carry less
  transport than N × (this round trip) / S per control step, whatever its services do.
* **chain** — an empty put handed on by relay processes, each putting it on to the next key as
  it arrives, until it is back with the sender: the floor of a dataflow in which each service sends
  its result on to the next one (the sim's observation to the policy, its embedding to the
  detector, …) instead of back to the controller. L hand-offs cost about L one-way legs where the
  controller's queries cost L round trips.
* **working chain** — the chain again, but each relay first computes as long as the hop it
  stands for (``HOP_WORK_MS``: numpy over 2 MiB) and the times leave that work out (each relay
  appends its own time to the payload, 8 bytes). While one relay works, the others and the hub
  sleep, as the services do while the policy plans or the matcher matches, so each hand-on wakes
  processes that went idle: the floor of a dataflow whose hops do work, above the plain chain's.

``python -m aba.app.bench_stack.floor ENDPOINT echo KEY`` / ``… ENDPOINT relay IN OUT [WORK_MS]``:
the helper processes (one line ``ready`` on stdout once declared; they end when their stdin closes).
"""

from __future__ import annotations

import contextlib
import itertools
import queue
import struct
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np

#: idle pauses before each exchange (s): none, and about one nominal chunk of sim steps
GAPS_S = (0.0, 0.04)
#: one-way legs of the chain: an OOD chunk's five exchanges (sim → policy → detector → matcher →
#: policy → sim) as hand-offs
CHAIN_LEGS = 5
#: the working chain's relays and their work (ms), one per hop after the sim's (the sender's):
#: about the in-process twin's stage times on an OOD chunk (BENCHMARKS.md)
HOP_WORK_MS = {"encode": 6.0, "score": 1.0, "match": 18.0, "act": 28.0}
_WORK_US = struct.Struct("<q")  # a working relay's own time, appended to the payload (µs)


def _work(ms: float, buf: np.ndarray) -> int:
    """Compute over ``buf`` until ``ms`` have passed; the µs it took."""
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < ms / 1e3:
        np.multiply(buf, 1.0000001, out=buf)
    return round((time.perf_counter() - t0) * 1e6)


def serve(endpoint: str, role: str, keys: Sequence[str]) -> None:
    """A helper: ``echo KEY`` answers every query on KEY with an empty reply; ``relay IN OUT``
    puts every sample it gets on IN on to OUT, unchanged; ``relay IN OUT WORK_MS`` computes for
    WORK_MS first and appends the µs it took (:func:`own_ms` reads them). Until stdin closes."""
    from aba.runtime.transport import client_config, open_session

    session = open_session(client_config(endpoint))
    if role == "echo":
        def answer(query: Any) -> None:
            with query:
                query.reply(query.key_expr, b"")

        declared = session.declare_queryable(keys[0], answer)
    elif role == "relay" and len(keys) == 3:
        out, work_ms, buf = session.declare_publisher(keys[1]), float(keys[2]), np.ones(256 * 1024)  # 2 MiB

        def work_and_hand_on(sample: Any) -> None:
            payload = sample.payload.to_bytes()
            out.put(payload + _WORK_US.pack(_work(work_ms, buf)))

        declared = session.declare_subscriber(keys[0], work_and_hand_on)
    elif role == "relay":
        out = session.declare_publisher(keys[1])
        declared = session.declare_subscriber(keys[0], lambda sample: out.put(sample.payload))
    else:
        raise SystemExit(f"unknown role {role!r}: echo or relay")
    sys.stdout.write("ready\n")
    sys.stdout.flush()
    sys.stdin.read()
    declared.undeclare()
    session.close()


class Helper:
    """One helper process on ``endpoint`` (a context manager: ended on exit, by its pid)."""

    def __init__(self, endpoint: str, role: str, *keys: str) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "aba.app.bench_stack.floor", endpoint, role, *keys],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout is not None
        if self.proc.stdout.readline().strip() != "ready":
            raise RuntimeError(f"the {role} process ended (exit {self.proc.wait(30)}); see its stderr above")

    def __enter__(self) -> Helper:
        return self

    def __exit__(self, *_exc: object) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.close()  # type: ignore[union-attr]
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)


class Echo(Helper):
    """The echo process: answers every query on ``key``."""

    def __init__(self, endpoint: str, key: str) -> None:
        super().__init__(endpoint, "echo", key)


def own_ms(appended: bytes, relays: int) -> float | None:
    """The working relays' own time (ms) from what they appended to a payload (one int64 µs
    each); None unless exactly ``relays`` times are there."""
    if len(appended) != relays * _WORK_US.size:
        return None
    return sum(us for (us,) in _WORK_US.iter_unpack(appended)) / 1e3


@contextlib.contextmanager
def relays(endpoint: str, root: str, legs: int = CHAIN_LEGS,
           work_ms: Sequence[float] = ()) -> Iterator[tuple[str, str]]:
    """``legs - 1`` relay processes handing a put on from ``<root>/0`` to ``<root>/<legs - 1>``,
    the i-th computing ``work_ms[i]`` first where given (then one per relay); yields the first and
    the last key (the sender puts on one, listens on the other)."""
    if work_ms and len(work_ms) != legs - 1:
        raise ValueError(f"{legs - 1} relays need {legs - 1} work times, not {len(work_ms)}")
    with contextlib.ExitStack() as stack:
        for i in range(legs - 1):
            work = (f"{work_ms[i]:g}",) if work_ms else ()
            stack.enter_context(Helper(endpoint, "relay", f"{root}/{i}", f"{root}/{i + 1}", *work))
        yield f"{root}/0", f"{root}/{legs - 1}"


def _timed(exchange: Callable[[], float | None], n: int, gaps: tuple[float, ...], warmup: int,
           what: str) -> dict[str, dict[str, float]]:
    """p50/p99 (ms) over ``n`` exchanges after ``warmup``, per idle pause before each; an exchange
    returns the ms of its own to leave out (the relays' work), None when it got no answer."""
    out = {}
    for gap in gaps:
        times = []
        for i in range(warmup + n):
            if gap:
                time.sleep(gap)
            t0 = time.perf_counter()
            own = exchange()
            ms = (time.perf_counter() - t0) * 1e3
            if own is None:
                raise RuntimeError(f"{what} did not answer")
            if i >= warmup:
                times.append(ms - own)
        a = np.asarray(times)
        out[f"gap_{round(gap * 1e3)}ms"] = {"p50": round(float(np.percentile(a, 50)), 3),
                                            "p99": round(float(np.percentile(a, 99)), 3), "n": n}
    return out


def _until(first: Callable[[], bool], what: str, bound_s: float = 10.0) -> None:
    """Retry ``first`` until it succeeds: "ready" can come before the hub has a helper's declarations."""
    deadline = time.monotonic() + bound_s
    while not first():
        if time.monotonic() > deadline:
            raise RuntimeError(f"{what} did not answer within {bound_s:g} s")
        time.sleep(0.05)


def round_trips(session: Any, key: str, n: int = 200, gaps: tuple[float, ...] = GAPS_S,
                warmup: int = 10) -> dict[str, dict[str, float]]:
    """Round trips (ms) of an empty query on ``key``: p50/p99 over ``n`` after ``warmup``, per idle
    pause before each query (``"gap_<ms>ms"``)."""
    def once(timeout: float) -> float | None:
        return 0.0 if [r for r in session.get(key, timeout=timeout) if r.ok is not None] else None

    _until(lambda: once(1.0) is not None, f"the echo on {key}")
    return _timed(lambda: once(5.0), n, gaps, warmup, f"the echo on {key}")


def chain_trips(session: Any, first: str, last: str, n: int = 200, gaps: tuple[float, ...] = GAPS_S,
                warmup: int = 10, working: int = 0) -> dict[str, dict[str, float]]:
    """Times (ms) from a put on ``first`` until the relays have handed it back on ``last``, less
    the own time of its ``working`` relays (each appends its own): p50/p99 over ``n`` after
    ``warmup``, per idle pause before each put. Each put carries its sequence number; one that is
    overtaken or lost, or that comes back without one time per working relay, fails the
    measurement (a 5 s bound)."""
    back: queue.SimpleQueue[bytes] = queue.SimpleQueue()
    sub = session.declare_subscriber(last, lambda sample: back.put(sample.payload.to_bytes()))
    pub = session.declare_publisher(first)
    seq = itertools.count(1)

    def once(timeout: float) -> float | None:
        tag = next(seq).to_bytes(8, "little")
        pub.put(tag)
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            try:
                got = back.get(timeout=left)
            except queue.Empty:
                break
            if got[:8] == tag:
                return own_ms(got[8:], working)
        return None

    try:
        _until(lambda: once(0.2) is not None, f"the relay chain {first} → {last}")
        return _timed(lambda: once(5.0), n, gaps, warmup, f"the relay chain {first} → {last}")
    finally:
        sub.undeclare()
        pub.undeclare()


if __name__ == "__main__":
    serve(sys.argv[1], sys.argv[2], sys.argv[3:])
