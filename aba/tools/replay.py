"""``aba replay``: republish a recording's raw channels, with their original timing.

Every raw message (exact msgpack bytes) is put on its recorded key — or, with ``namespace``, on
the same key under ``aba/<namespace>/`` — in the order the recorder received them (per key: the
order of arrival), message *i* at ``t_start + (log_time_i − log_time_0) / rate`` (``rate`` 0: as
fast as the session takes them). Publishers use blocking congestion control, so a full queue
delays a message instead of dropping it, and ``aba replay`` opens its session without shared
memory: each payload travels in the link's bytes, so the last messages, still on their way when
the replay exits, do not refer to the exited process's shared memory (which a subscriber could no
longer map). Replay into a namespace where no controller drives the
same sim: the recorded ``sim/action`` chunks would drive it.

The file is validated first (:func:`aba.tools.recording_reader.load_recording`), so a corrupt, truncated
or foreign file is refused before anything is published.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from aba.tools.recording_reader import Recording, iter_raw, load_recording
from aba_proto.keys import PREFIX, check_chunk


def remap(key: str, namespace: str | None) -> str:
    """``aba/<old>/rest`` → ``aba/<namespace>/rest``; other keys (and ``namespace`` None) unchanged."""
    if namespace is None:
        return key
    parts = key.split("/")
    if len(parts) >= 3 and parts[0] == PREFIX:
        parts[1] = check_chunk(namespace, "namespace")
    return "/".join(parts)


@dataclass
class ReplayResult:
    """What a replay published: counts per key, wall time, and whether it was stopped early."""

    messages: int = 0
    bytes: int = 0
    keys: Counter[str] = field(default_factory=Counter)
    seconds: float = 0.0
    recorded_s: float = 0.0
    stopped: bool = False

    def to_json(self) -> dict[str, Any]:
        return {"messages": self.messages, "bytes": self.bytes, "keys": dict(self.keys),
                "seconds": round(self.seconds, 3), "recorded_s": round(self.recorded_s, 3), "stopped": self.stopped}


def wait_for_subscribers(publishers: dict[str, Any], timeout: float) -> bool:
    """Wait (≤ ``timeout`` s) until some publisher has a matching subscriber; True if one has."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if any(p.matching_status.matching for p in publishers.values()):  # the status object itself is always truthy
            return True
        time.sleep(0.05)
    return any(p.matching_status.matching for p in publishers.values())


def _encoding(payload: bytes) -> Any:
    """The Zenoh encoding a live service gives this payload (its message type, read from the
    envelope's first entry without unpacking the body), or None (Zenoh's default) for a payload
    that is not one of ours."""
    import msgpack

    from aba_proto import registered_types
    from aba_runtime.transport import encoding

    try:
        envelope = msgpack.Unpacker(raw=False)
        envelope.feed(payload)
        envelope.read_map_header()
        key, mtype = envelope.unpack(), envelope.unpack()
    except Exception:  # not msgpack, not a map: replayed as it was recorded
        return None
    cls = registered_types().get(mtype) if key == "type" and isinstance(mtype, str) else None
    return None if cls is None else encoding(cls)


def replay(session: Any, path: Path | str, namespace: str | None = None, rate: float = 1.0,
           stop: Callable[[], bool] = lambda: False, wait_s: float = 2.0,
           recording: Recording | None = None) -> ReplayResult:
    """Publish ``path``'s raw messages on ``session``; see the module docstring. ``wait_s``: how
    long to wait for a subscriber before the first message (0: not at all)."""
    import zenoh

    if rate < 0:
        raise ValueError(f"rate must be ≥ 0, not {rate}")
    rec = recording or load_recording(path)
    publishers = {c.key or c.topic: session.declare_publisher(remap(c.key or c.topic, namespace),
                                                              congestion_control=zenoh.CongestionControl.BLOCK)
                  for c in rec.raw_channels}
    result = ReplayResult(recorded_s=rec.duration_s)
    try:
        if wait_s > 0:
            wait_for_subscribers(publishers, wait_s)
        t_wall0 = time.monotonic()
        t_log0: int | None = None
        for t_ns, key, payload in iter_raw(rec.path):
            if t_log0 is None:
                t_log0 = t_ns
            if rate > 0:
                due = t_wall0 + (t_ns - t_log0) / 1e9 / rate
                while (left := due - time.monotonic()) > 0 and not stop():
                    time.sleep(min(left, 0.1))
            if stop():
                result.stopped = True
                break
            publishers[key].put(payload, encoding=_encoding(payload))
            result.messages += 1
            result.bytes += len(payload)
            result.keys[remap(key, namespace)] += 1
        result.seconds = time.monotonic() - t_wall0
    finally:
        for p in publishers.values():
            p.undeclare()
    return result
