"""Server timing: how long a service worked on a reply, sent beside the payload.

Every reply of a service's queryable, and every observation the sim publishes, carries a Zenoh
*attachment* (bytes next to the payload; the payload's message schema is untouched) holding the
seconds the service spent on it: for a query, from its payload's arrival in the handler to the
reply's encoding (decode, work, encode); for an observation, that control step (physics,
rendering, encoding). A caller's round trip minus this is what the transport cost it: the hops,
the queues and the hand-offs between threads and processes (``aba bench stack``).

The attachment is a msgpack map ``{"service_us": <int>}``; a hand-off of the hand-off loop
(``aba_proto.Handoff``) carries ``{"hops_us": {<hop>: <int>, ...}, "stamps_ns": [...]}`` instead,
each hop adding its own time (decode, work, encode) to those before it, and its
:class:`HopStamp`: when its payload arrived, when its work began (the sim's hops wait for its
physics thread) and when it was handed on (``time.monotonic_ns``, the host's CLOCK_MONOTONIC).
With the controller's own stamps, :func:`chain_segments` splits a chain's transport into its legs:
where the time between the services goes (``aba bench stack``). Stamps compare only between
processes on one host; a chain whose stamps do not follow one another (hosts with other clocks)
has no segments. Reading an attachment never raises: a missing or malformed one (an older
service, another sender) reads as None, {} or [].
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import msgpack

KEY = "service_us"


def pack_service_time(seconds: float) -> bytes:
    """``seconds`` (≥ 0) → the attachment bytes (whole microseconds)."""
    return msgpack.packb({KEY: max(0, round(seconds * 1e6))})


def unpack_service_time(raw: bytes | None) -> float | None:
    """The attachment's service time in seconds, or None where there is none or it is malformed."""
    if not raw:
        return None
    try:
        value = msgpack.unpackb(raw).get(KEY)
    except Exception:  # msgpack raises several types; any of them means "not a server timing"
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        return None
    return value / 1e6


HOPS_KEY = "hops_us"
STAMPS_KEY = "stamps_ns"
MAX_HOPS = 64  # more in one attachment is not a chain of this loop


class HopStamp(NamedTuple):
    """One hop's times on the host's monotonic clock (ns): its payload's arrival (Zenoh's callback),
    the start of its work (after any wait for the thread it runs on) and its hand-on (encoded,
    just before the put)."""

    hop: str
    arrived_ns: int
    started_ns: int
    left_ns: int


def pack_hop_times(times: dict[str, int], stamps: Sequence[HopStamp] = ()) -> bytes:
    """The hand-off loop's attachment: each hop so far → its own time (whole µs, ≥ 0), and the
    hops' stamps in route order."""
    out: dict[str, object] = {HOPS_KEY: {str(k): max(0, int(v)) for k, v in times.items()}}
    if stamps:
        out[STAMPS_KEY] = [[s.hop, int(s.arrived_ns), int(s.started_ns), int(s.left_ns)] for s in stamps]
    return msgpack.packb(out)


def _int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def _times(value: object) -> dict[str, int]:
    if not isinstance(value, dict) or len(value) > MAX_HOPS:
        return {}
    return {k: v for k, v in value.items() if isinstance(k, str) and _int(v)}


def _stamps(value: object) -> list[HopStamp]:
    if not isinstance(value, list) or len(value) > MAX_HOPS:
        return []
    out = []
    for s in value:
        if not (isinstance(s, list) and len(s) == 4 and isinstance(s[0], str) and all(_int(v) for v in s[1:])):
            return []
        out.append(HopStamp(*s))
    return out


def unpack_hops(raw: bytes | None) -> tuple[dict[str, int], list[HopStamp]]:
    """A hand-off attachment, read once: its hop times and its hops' stamps in route order; ({}, [])
    where there are none, and each {} or [] where it is malformed (never raises: they are for
    measuring, a bad attachment must not stop the chain)."""
    if not raw:
        return {}, []
    try:
        value = msgpack.unpackb(raw)
        times, stamps = value.get(HOPS_KEY), value.get(STAMPS_KEY)
    except Exception:  # msgpack raises several types, and a non-map has no .get: no hop times
        return {}, []
    return _times(times), _stamps(stamps)


def chain_segments(started_ns: int, sent_ns: int, stamps: Sequence[HopStamp], arrived_ns: int,
                   resumed_ns: int) -> dict[str, float]:
    """Where a chain's transport went (µs), from the controller's stamps — it began encoding the
    chain at ``started_ns``, put it at ``sent_ns``, its result arrived at ``arrived_ns`` and the
    controller's loop had it decoded at ``resumed_ns`` — and the hops' (:class:`HopStamp`):

    * ``encode@controller``: the chain's encoding; ``wake@controller``: the result's decoding and
      the hand-off from Zenoh's thread to the loop's;
    * ``<from>→<to>`` (``controller→match``, ``match→act``, …, ``score→controller``): a leg, from
      the put to the next hop's arrival (the put, Zenoh's queues, the hub, the wake-up);
    * ``wait@<hop>``: from a hop's arrival to the start of its work (the sim's physics thread).

    With the hops' own work (their ``hops_us``), these add up to the chain's time. {} where the
    stamps do not follow one another (other hosts' clocks) or there are none."""
    if not stamps:
        return {}
    out = {"encode@controller": sent_ns - started_ns}
    prev, left = "controller", sent_ns
    for s in stamps:
        out[f"{prev}→{s.hop}"] = s.arrived_ns - left
        out[f"wait@{s.hop}"] = s.started_ns - s.arrived_ns
        if s.left_ns < s.started_ns:
            return {}
        prev, left = s.hop, s.left_ns
    out[f"{prev}→controller"] = arrived_ns - left
    out["wake@controller"] = resumed_ns - arrived_ns
    if any(v < 0 for v in out.values()):
        return {}
    return {k: v / 1e3 for k, v in out.items()}
