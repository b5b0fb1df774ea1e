"""Malformed input on every key a client can send to, and what it does to the services: :func:`fuzz`,
the fuzz phase of ``aba lab chaos``, and its :class:`FuzzReport`.

**What it sends.** For each target (:func:`aba_lab.chaos.fuzz_keys.fuzz_targets`: every queryable
of ``aba_proto.keys.KEY_TABLE`` — one per matcher worker and per instance status key — and every
subscriber key, ``sim/action``, as puts) ``per_key`` payloads from
:func:`aba_lab.chaos.fuzz_payloads.malformed_payloads`, cycling through its kinds (random bytes,
truncated, not an envelope, wrong type or version, missing, unknown or mistyped fields, NaN
arrays, huge declared arrays, deep nesting, oversized), each refused by the codec.

**What it measures**, per target (:class:`aba_lab.chaos.fuzz_send.TargetStats`): the replies, by
outcome — ``ErrorReply`` codes (``error_codes``: ``protocol``, ``busy``, ...), ``accepted`` (an
ordinary reply: the service took garbage for a request; a status key, whose request has no
payload, ignores what it is sent and answers every query so far), ``no_reply`` (the query ended
without one: timed out, or no queryable), ``reply_errors`` (an error reply that is no
``ErrorReply``), ``bad_replies`` (an ok reply that is no message), ``send_errors``; the same by
payload kind; a few examples of each outcome; the outages a key went through
(:mod:`aba_lab.chaos.fuzz_send` says how sending waits them out). Per service instance
(:class:`aba_lab.chaos.fuzz_processes.InstanceStats`): its memory before and after, whether the
process is still the same live one, its rejected-message count before and after, and how often
its liveliness token went away (``session_drops``: every token at once, i.e. the fuzzer's own
link to the hub).
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import zenoh
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from aba_lab.chaos.fuzz_keys import FuzzTarget
from aba_lab.chaos.fuzz_processes import InstanceStats, measure_after, measure_before, service_statuses
from aba_lab.chaos.fuzz_send import FuzzRun, Liveliness, TargetStats, fuzz_one, split_drops


@dataclass
class FuzzReport:
    """The fuzz's figures; :meth:`to_json` is what ``aba lab chaos`` stores."""

    seed: int
    per_key: int
    timeout_s: float
    in_flight: int
    wall_s: float
    targets: list[TargetStats]
    instances: dict[str, InstanceStats]
    session_drops: int = 0  # times every instance's token went at once: the fuzzer's own link dropped

    def to_json(self) -> dict[str, Any]:
        totals: Counter[str] = Counter()
        kinds: Counter[str] = Counter()
        for t in self.targets:
            totals.update(t.outcomes)
            for kind, c in t.by_payload.items():
                kinds[kind] += sum(c.values())
        return {
            "seed": self.seed, "per_key": self.per_key, "timeout_s": self.timeout_s, "in_flight": self.in_flight,
            "wall_s": round(self.wall_s, 1),
            "sent": sum(t.sent for t in self.targets), "totals": dict(sorted(totals.items())),
            "kinds": dict(sorted(kinds.items())),
            "targets": {t.target.key: t.to_json() for t in self.targets},
            "instances": {iid: i.to_json() for iid, i in sorted(self.instances.items())},
            "all_alive": all(i.alive for i in self.instances.values()),
            "outages": sum(len(t.outages_s) for t in self.targets),
            "liveliness_drops": sum(i.liveliness_drops for i in self.instances.values()),
            "session_drops": self.session_drops,
        }


def _progress(enabled: bool) -> Progress:
    return Progress(TextColumn("fuzz {task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    disable=not enabled, transient=False)


def fuzz(session: zenoh.Session, targets: Sequence[FuzzTarget], per_key: int, seed: int, pids: Mapping[str, int],
         timeout_s: float = 10.0, in_flight: int = 16, progress: bool = True, *, max_large: int = 2,
         settle_s: float = 2.0) -> FuzzReport:
    """Send ``per_key`` malformed payloads to each target over ``session``, at most ``in_flight``
    queries outstanding, each given ``timeout_s``; measure the instances in ``pids`` (instance id →
    pid; the status replies' pids fill in the others) before and, ``settle_s`` after the last
    reply, after. ``max_large``: ``oversized`` payloads per target. The targets share one namespace;
    its liveliness tokens are watched (drops per instance, and a put waits for its service's)."""
    if not targets:
        return FuzzReport(seed, per_key, timeout_s, in_flight, 0.0, [], {})
    alive = Liveliness(session, targets[0].key.split("/")[1])
    try:
        statuses = service_statuses(session, targets, timeout_s)
        instances = measure_before(pids, statuses)
        results = []
        t0 = time.monotonic()
        with _progress(progress) as bar:
            task = bar.add_task("", total=per_key * len(targets))
            run = FuzzRun(session, per_key, seed, timeout_s, max_large, threading.Semaphore(max(1, in_flight)), alive,
                          lambda: bar.advance(task))
            for target in targets:
                bar.update(task, description=target.key)
                results.append(fuzz_one(run, target))
        wall = time.monotonic() - t0
        time.sleep(settle_s)
        drops, session_drops = split_drops(alive.drops, list(instances))
        measure_after(instances, service_statuses(session, targets, timeout_s), drops)
    finally:
        alive.close()
    return FuzzReport(seed, per_key, timeout_s, in_flight, wall, results, instances, session_drops)


__all__ = ["FuzzReport", "fuzz"]
