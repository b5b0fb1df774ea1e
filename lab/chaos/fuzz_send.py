"""Sending one fuzz's payloads and counting what comes back: :func:`fuzz_one` sends ``per_key``
payloads (:func:`aba_lab.chaos.fuzz_payloads.malformed_payloads`) to one target and gives its
:class:`TargetStats` — the replies by outcome (``ErrorReply`` codes, ``accepted``, ``no-reply``,
``unavailable``, ``reply-error``, ``bad-reply``, ``send-error``), the same by payload kind, a few
examples of each, and the outages.

A key can stop being served in the middle (a service whose link to the hub drops loses its
queryables and token until it reconnects): a query then ends at once with no reply
(``unavailable``, apart from timeouts), and sending pauses until the key answers again (a put:
until its service has a live token, watched by :class:`Liveliness`), each pause recorded in
``outages_s``; a key not back within ``3 · timeout_s`` is given up (``abandoned``, fewer
``sent``). Every wait is bounded: queries by ``timeout_s`` (at most ``in_flight`` outstanding,
answered through reply callbacks), the rest by a grace period (:data:`GRACE_S`).
"""

from __future__ import annotations

import threading
import time
import zlib
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh

from aba_lab.chaos.fuzz_keys import FuzzTarget
from aba_lab.chaos.fuzz_payloads import malformed_payloads
from aba_proto import ErrorReply, Keys, ProtocolError, decode

#: how long past ``timeout_s`` a query's end is waited for before it counts as no reply
GRACE_S = 5.0


class Liveliness:
    """The live ``(service, id)`` tokens of the namespace, and when each went away."""

    def __init__(self, session: zenoh.Session, namespace: str) -> None:
        self.keys = Keys(namespace)
        self.live: set[tuple[str, str]] = set()
        self.drops: list[tuple[float, str]] = []  # (monotonic time, instance id)
        self._sub = session.liveliness().declare_subscriber(self.keys.alive_all, self._on, history=True)

    def _on(self, sample: zenoh.Sample) -> None:
        parsed = self.keys.parse_alive(str(sample.key_expr))
        if parsed is None:
            return
        if sample.kind == zenoh.SampleKind.PUT:
            self.live.add(parsed)
        else:
            self.live.discard(parsed)
            self.drops.append((time.monotonic(), parsed[1]))

    def serves(self, service: str) -> bool:
        return any(s == service for s, _ in list(self.live))

    def close(self) -> None:
        self._sub.undeclare()


def split_drops(drops: Sequence[tuple[float, str]], instances: Sequence[str],
                within_s: float = 1.0) -> tuple[Counter[str], int]:
    """(drops per instance, session drops) from (time, instance id) token losses: every instance's
    token going within ``within_s`` of each other is the watching session's own link to the hub
    dropping, not theirs."""
    clusters: list[list[tuple[float, str]]] = []
    for t, iid in sorted(drops):
        if clusters and t - clusters[-1][-1][0] <= within_s:
            clusters[-1].append((t, iid))
        else:
            clusters.append([(t, iid)])
    everyone = set(instances)
    own: Counter[str] = Counter()
    session = 0
    for c in clusters:
        if len(everyone) > 1 and everyone <= {iid for _, iid in c}:
            session += 1
        else:
            own.update(iid for _, iid in c)
    return own, session


@dataclass
class FuzzRun:
    """What every send of one fuzz shares."""

    session: zenoh.Session
    per_key: int
    seed: int
    timeout_s: float
    max_large: int
    slots: threading.Semaphore
    alive: Liveliness
    advance: Callable[[], None]

    @property
    def outage_wait_s(self) -> float:
        """How long a key that stopped being served is waited for before the target is given up."""
        return 3 * self.timeout_s


@dataclass
class _Pending:
    payload: str
    t0: float
    timeout_s: float
    outage: threading.Event
    outcome: str = ""
    detail: str = ""
    done: threading.Event = field(default_factory=threading.Event)

    def on_reply(self, reply: zenoh.Reply) -> None:
        if not self.outcome:
            self.outcome, self.detail = _classify(reply)

    def on_end(self) -> None:
        if not self.outcome:
            waited = time.monotonic() - self.t0
            if waited >= 0.95 * self.timeout_s:
                self.outcome, self.detail = "no-reply", f"timed out after {waited:.1f} s"
            else:  # the query ended at once: nothing serves the key (now)
                self.outcome, self.detail = "unavailable", "no queryable answered"
                self.outage.set()
        self.done.set()


def _classify(reply: zenoh.Reply) -> tuple[str, str]:
    """(outcome, detail) of a query's first reply."""
    if reply.ok is not None:
        try:
            return "accepted", decode(reply.ok.payload.to_bytes()).TYPE
        except ProtocolError as exc:
            return "bad-reply", str(exc)[:200]
    raw = reply.err.payload.to_bytes()
    try:
        err = decode(raw, ErrorReply)
    except ProtocolError:
        return ("no-reply" if b"Timeout" in raw else "reply-error"), repr(raw[:200])
    return f"error:{err.code}", err.reason[:200]


@dataclass
class TargetStats:
    """What one target's payloads got: outcome → count, by payload kind, a few examples; the
    outages (seconds the key was not served, waited out before going on)."""

    target: FuzzTarget
    sent: int = 0
    outcomes: Counter[str] = field(default_factory=Counter)
    by_payload: dict[str, Counter[str]] = field(default_factory=dict)
    examples: list[dict[str, str]] = field(default_factory=list)
    outages_s: list[float] = field(default_factory=list)
    abandoned: bool = False

    def add(self, payload: str, outcome: str, detail: str) -> None:
        self.outcomes[outcome] += 1
        self.by_payload.setdefault(payload, Counter())[outcome] += 1
        if sum(e["outcome"] == outcome for e in self.examples) < 3:
            self.examples.append({"outcome": outcome, "payload": payload, "detail": detail})

    def to_json(self) -> dict[str, Any]:
        o = self.outcomes
        return {
            "kind": self.target.kind, "service": self.target.service, "entry": self.target.entry,
            "request": self.target.request.TYPE if self.target.request else None, "sent": self.sent,
            "error_codes": {k.partition(":")[2]: v for k, v in sorted(o.items()) if k.startswith("error:")},
            "accepted": o["accepted"], "no_reply": o["no-reply"] + o["unavailable"], "timeouts": o["no-reply"],
            "unavailable": o["unavailable"], "reply_errors": o["reply-error"], "bad_replies": o["bad-reply"],
            "send_errors": o["send-error"], "outages_s": self.outages_s, "abandoned": self.abandoned,
            "by_payload": {k: dict(sorted(v.items())) for k, v in sorted(self.by_payload.items())},
            "examples": self.examples,
        }


def _served(run: FuzzRun, target: FuzzTarget) -> bool:
    """Is the key served now? A query: any reply to an empty one (bounded); a put: a live token
    of its service."""
    if target.kind == "put":
        return run.alive.serves(target.service)
    try:
        return any(True for _ in run.session.get(target.key, timeout=min(1.0, run.timeout_s)))
    except Exception:
        return False


def _wait_served(run: FuzzRun, target: FuzzTarget, stats: TargetStats) -> bool:
    """Wait, at most :attr:`FuzzRun.outage_wait_s`, for the key to be served again; records the outage."""
    t0 = time.monotonic()
    while not _served(run, target):
        if time.monotonic() - t0 > run.outage_wait_s:
            stats.outages_s.append(round(time.monotonic() - t0, 1))
            return False
        time.sleep(0.1)
    stats.outages_s.append(round(time.monotonic() - t0, 1))
    return True


def _send_put(run: FuzzRun, target: FuzzTarget, stats: TargetStats, kind: str, payload: bytes) -> None:
    try:
        run.session.put(target.key, payload, congestion_control=zenoh.CongestionControl.BLOCK)  # not dropped when queues are full
        stats.add(kind, "sent", "")
    except Exception as exc:  # a refused put is an outcome to count, not a reason to stop
        stats.add(kind, "send-error", f"{type(exc).__name__}: {exc}"[:200])
    run.advance()


def _send_query(run: FuzzRun, target: FuzzTarget, kind: str, payload: bytes, outage: threading.Event) -> _Pending:
    run.slots.acquire(timeout=run.timeout_s + GRACE_S)  # a slot whose query never ended is given up after a while
    p = _Pending(kind, time.monotonic(), run.timeout_s, outage)

    def end() -> None:
        p.on_end()
        run.slots.release()
        run.advance()

    try:
        run.session.get(target.key, zenoh.handlers.Callback(p.on_reply, end), payload=payload, timeout=run.timeout_s)
    except Exception as exc:
        p.outcome, p.detail = "send-error", f"{type(exc).__name__}: {exc}"[:200]
        end()
    return p


def _outage(run: FuzzRun, target: FuzzTarget, outage: threading.Event) -> bool:
    """Did the key stop being served (a query found no queryable; a put's service has no token)?"""
    return outage.is_set() if target.kind == "query" else not run.alive.serves(target.service)


def fuzz_one(run: FuzzRun, target: FuzzTarget) -> TargetStats:
    """``per_key`` payloads to one target. When the key stops being served (a service's link to
    the hub dropped) sending pauses until it is back, so the payloads reach the service; a key not
    back within :attr:`FuzzRun.outage_wait_s` is given up (``abandoned``, fewer sent)."""
    stats = TargetStats(target)
    rng = np.random.default_rng([run.seed, zlib.crc32(target.key.encode())])
    pending, outage = [], threading.Event()
    for kind, payload in malformed_payloads(rng, target.request, run.per_key, run.max_large):
        if _outage(run, target, outage):
            if not _wait_served(run, target, stats):
                stats.abandoned = True
                break
            outage.clear()
        stats.sent += 1
        if target.kind == "put":
            _send_put(run, target, stats, kind, payload)
        else:
            pending.append(_send_query(run, target, kind, payload, outage))
        del payload
    deadline = time.monotonic() + run.timeout_s + GRACE_S
    for p in pending:
        if not p.done.wait(max(0.0, deadline - time.monotonic())):
            p.outcome, p.detail = p.outcome or "no-reply", p.detail or "the query did not end"
        stats.add(p.payload, p.outcome, p.detail)
    return stats
