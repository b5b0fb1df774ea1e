"""Server timing: how long a service worked on a reply, sent beside the payload.

Every reply of a service's queryable, and every observation the sim publishes, carries a Zenoh
*attachment* (bytes next to the payload; the payload's message schema is untouched) holding the
seconds the service spent on it: for a query, from its payload's arrival in the handler to the
reply's encoding (decode, work, encode); for an observation, that control step (physics,
rendering, encoding). A caller's round trip minus this is what the transport cost it: the
network, the queues and the hand-offs between threads and processes (``aba bench stack``).

The attachment is a msgpack map ``{"service_us": <int>}``. Reading it never raises: a missing
or malformed one (an older service, another sender) reads as None.
"""

from __future__ import annotations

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
