"""Malformed input on every key a client can send to, and what it does to the services.

**What it sends.** For each target — every queryable of ``aba_proto.keys.KEY_TABLE`` (one per
matcher worker and per instance status key) and every subscriber key (``sim/action``, as puts) —
``per_key`` payloads from :func:`malformed_payloads`, cycling through :data:`KINDS`:

- ``random-bytes``: 0–512 random bytes (at least one for a key without a request payload);
- ``truncated``: a valid encoded request of the key's class, cut short (msgpack is prefix-free, so
  no cut decodes);
- ``not-an-envelope``: msgpack of an int, list, string, nil, or a map without ``{type, v, body}``;
- ``wrong-type``: a valid body under another registered type name, or an unknown one;
- ``wrong-version``: the right type with ``v`` 99, -1, the next version, a string, a bool;
- ``missing-field`` / ``unknown-field``: a required field removed / a field the schema lacks added;
- ``wrong-field-type``: a string where an array, int or map is (an int where a string is);
- ``nan-array``: an array field full of NaN/±inf. The schema has no finiteness constraint
  (``ArraySpec`` checks dtype and shape only), so NaN in an allowed dtype is valid on the wire;
  these arrays come in a dtype the field refuses (float64 for float32) or with an extra dimension;
- ``huge-declared-array``: an array header declaring (10⁹, 10) elements or more over a few bytes;
- ``deep-nesting``: 10,000–12,000 nested one-element lists or maps, written byte by byte (``0x91``
  repeated), bare or as a field of the envelope's body;
- ``oversized``: 8–64 MiB (a huge string/array blob in a valid envelope, or zeros) or just over
  the codec's 64 MiB cap; at most ``max_large`` per call, the rest become ``random-bytes``.

Every payload is refused by ``aba_proto.decode(payload, cls)`` with ``ProtocolError``
(tests/unit/test_chaos_fuzz.py holds them to it); for a key without a request payload (``cls``
None: the status keys) they are refused by ``decode(payload)`` as any message at all.

**What it measures**, per target: the replies, by outcome — ``ErrorReply`` codes
(``error_codes``: ``protocol``, ``busy``, ...), ``accepted`` (an ordinary reply: the service took
garbage for a request; a status key, whose request has no payload, ignores what it is sent and
answers every query so far), ``no_reply`` (the query ended without one: timed out, or no queryable),
``reply_errors`` (an error reply that is no ``ErrorReply``), ``bad_replies`` (an ok reply that is
no message), ``send_errors``; the same by payload kind; a few examples of each outcome. Per
service instance: its VmRSS (``/proc/<pid>/status``, MiB) before and after, split into RssAnon
(its own memory) and RssShmem (shared memory it maps: Zenoh's segments of the peers that sent it
payloads over 3 KB, the fuzzer's among them), peak (VmHWM),
whether the process is still the same live one, and its status reply's rejected-message count
before and after (the only trace a put leaves), and how often its liveliness token went away
(``session_drops``: every token at once, i.e. the fuzzer's own link to the hub).

A key can stop being served in the middle (a service whose link to the hub drops loses its
queryables and token until it reconnects): a query then ends at once with no reply
(``unavailable``, apart from ``timeouts``), and sending pauses until the key answers again (a put:
until its service has a live token), each pause recorded in ``outages_s``; a key not back within
``3 · timeout_s`` is given up (``abandoned``, fewer ``sent``). Every wait is bounded: queries by
``timeout_s`` (at most ``in_flight`` outstanding, answered through reply callbacks), the rest by a
grace period.
"""

from __future__ import annotations

import dataclasses
import threading
import time
import types
import typing
import zlib
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cache
from typing import Any, Union, get_args, get_origin

import msgpack
import numpy as np
import zenoh
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from aba_proto import (
    Embedding,
    ErrorReply,
    Keys,
    Message,
    ProtocolError,
    ServiceStatus,
    decode,
    registered_types,
)
from aba_proto.codec import MAX_ARRAY_ELEMENTS, MAX_MESSAGE_BYTES, ArraySpec
from aba_proto.keys import KEY_TABLE, KeySpec
from aba_runtime.clients import query
from aba_runtime.retry import ServiceError

KINDS = ("random-bytes", "truncated", "not-an-envelope", "wrong-type", "wrong-version", "missing-field",
         "unknown-field", "wrong-field-type", "nan-array", "huge-declared-array", "deep-nesting", "oversized")
#: what a key without a request payload gets garbage built from (a class with arrays, strings, ints)
STAND_IN: type[Message] = Embedding
#: the size of every free (None) dimension in :func:`example_message`
EXAMPLE_DIM = 8
MIB = 1 << 20
LARGE_BYTES = (8 * MIB, 64 * MIB)
#: how long past ``timeout_s`` a query's end is waited for before it counts as no reply
GRACE_S = 5.0


# --------------------------------------------------------------------------- schema


@dataclass(frozen=True)
class _Field:
    name: str
    hint: Any  # Optional stripped
    spec: ArraySpec | None
    required: bool

    @property
    def shape(self) -> str:
        """``array`` / ``dict`` / ``list`` (holding arrays), or ``""`` for a field without arrays."""
        if self.spec is None:
            return ""
        return {dict: "dict", list: "list"}.get(get_origin(self.hint), "array")


def _strip_optional(hint: Any) -> Any:
    if get_origin(hint) in (Union, types.UnionType):
        args = [a for a in get_args(hint) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return hint


@cache
def _fields(cls: type[Message]) -> tuple[_Field, ...]:
    hints = typing.get_type_hints(cls, localns=vars(typing))
    return tuple(
        _Field(f.name, _strip_optional(hints[f.name]), f.metadata.get("array"),
               f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING)
        for f in dataclasses.fields(cls)
    )


# --------------------------------------------------------------------------- valid examples


def _example_array(spec: ArraySpec | None, rng: np.random.Generator) -> np.ndarray:
    dtype = np.dtype(spec.dtypes[0] if spec is not None else "float32")
    shape = tuple(EXAMPLE_DIM if d is None else d for d in (spec.shape if spec and spec.shape is not None else (None,)))
    if dtype.kind == "f":
        return rng.random(shape).astype(dtype)
    if dtype.kind == "b":
        return np.zeros(shape, dtype)
    return rng.integers(0, 5, shape).astype(dtype)


def _example_value(hint: Any, spec: ArraySpec | None, rng: np.random.Generator) -> Any:
    hint = _strip_optional(hint)
    if hint is np.ndarray:
        return _example_array(spec, rng)
    if isinstance(hint, type) and issubclass(hint, Message):
        return example_message(hint, rng)
    scalars: dict[Any, Callable[[], Any]] = {
        bool: lambda: False, int: lambda: int(rng.integers(0, 100)), float: lambda: float(rng.random()),
        str: lambda: f"fuzz-{int(rng.integers(10**6))}", bytes: lambda: rng.bytes(8),
    }
    if hint in scalars:
        return scalars[hint]()
    if get_origin(hint) is list:
        return [_example_value(get_args(hint)[0], spec, rng)]
    if get_origin(hint) is dict:
        kt, vt = get_args(hint)
        return {"front" if kt is str else _example_value(kt, None, rng): _example_value(vt, spec, rng)}
    return None  # Any


def example_message(cls: type[Message], rng: np.random.Generator) -> Message:
    """A valid instance of ``cls`` built from its schema: every array-bearing field filled
    (``ArraySpec`` dtype, free dimensions of size :data:`EXAMPLE_DIM`, so batch/history sizes
    agree), required scalars drawn from ``rng``, other fields left at their defaults."""
    values = {f.name: _example_value(f.hint, f.spec, rng) for f in _fields(cls) if f.required or f.spec is not None}
    try:
        return cls(**values)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"cannot build an example {cls.TYPE} from its schema: {exc}") from None


# --------------------------------------------------------------------------- malformed payloads


def _pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _nd(dtype: str, shape: Sequence[int], data: bytes) -> dict[str, Any]:
    return {"__nd__": 1, "dtype": dtype, "shape": list(shape), "data": data}


def _in_field(f: _Field, value: Any) -> Any:
    """An array-shaped wire value as the field holds it (in a map or list for such fields)."""
    return {"front": value} if f.shape == "dict" else [value] if f.shape == "list" else value


class _Maker:
    """Builds each kind of malformed payload for one class (``None``: :data:`STAND_IN`, with
    type names no message has, so nothing decodes as any message)."""

    def __init__(self, rng: np.random.Generator, cls: type[Message] | None) -> None:
        self.rng, self.bare = rng, cls is None
        self.cls = STAND_IN if cls is None else cls
        self.valid = example_message(self.cls, rng).encode()
        self.body: dict[str, Any] = msgpack.unpackb(self.valid, raw=False, strict_map_key=False)["body"]
        self.fields = _fields(self.cls)
        self.arrays = [f for f in self.fields if f.spec is not None]
        self.typed = [f for f in self.fields if f.hint is not Any]

    def pick(self, seq: Sequence[Any]) -> Any:
        return seq[int(self.rng.integers(len(seq)))]

    def envelope(self, body: Any, mtype: Any = None, version: Any = None) -> bytes:
        return _pack({"type": self.cls.TYPE if mtype is None else mtype,
                      "v": self.cls.VERSION if version is None else version, "body": body})

    def with_field(self, name: str, value: Any) -> bytes:
        return self.envelope({**self.body, name: value})

    def array_slot(self) -> tuple[_Field, bool]:
        """An array field (True), else a typed scalar field an array map is wrong for (False)."""
        return (self.pick(self.arrays), True) if self.arrays else (self.pick(self.typed), False)

    # -- the kinds
    def random_bytes(self) -> bytes:
        return self.rng.bytes(int(self.rng.integers(1 if self.bare else 0, 513)))

    def truncated(self) -> bytes:
        return self.valid[: int(self.rng.integers(1 if self.bare else 0, len(self.valid)))]

    def not_an_envelope(self) -> bytes:
        choices = [int(self.rng.integers(-(2**40), 2**40)), [1, "two", None], "Observation", None, 3.5,
                   {"type": self.cls.TYPE, "body": self.body}, {"type": self.cls.TYPE, "v": 1, "body": {}, "x": 0}]
        return _pack(self.pick(choices))

    def wrong_type(self) -> bytes:
        others = [] if self.bare else [t for t in sorted(registered_types()) if t != self.cls.TYPE]
        return self.envelope(self.body, mtype=self.pick([*others, "NoSuchMessage", "", 42, self.cls.TYPE.lower()]))

    def wrong_version(self) -> bytes:
        return self.envelope(self.body, version=self.pick([99, -1, self.cls.VERSION + 1, "1", True, 1.5]))

    def missing_field(self) -> bytes:
        required = [f.name for f in self.fields if f.required]
        if not required:  # nothing to leave out of the body: leave out the body
            return _pack({"type": self.cls.TYPE, "v": self.cls.VERSION})
        gone = self.pick(required)
        return self.envelope({k: v for k, v in self.body.items() if k != gone})

    def unknown_field(self) -> bytes:
        name = self.pick([f"fuzz_{int(self.rng.integers(10**6))}", 7, "__nd__"])
        return self.envelope({**self.body, name: self.pick([0, "x", None, [1]])})

    def wrong_field_type(self) -> bytes:
        f = self.pick(self.typed)
        return self.with_field(f.name, 12345 if f.hint is str else "fuzz")

    def nan_array(self) -> bytes:
        float_arrays = [f for f in self.arrays if any(np.dtype(d).kind == "f" for d in f.spec.dtypes)]  # type: ignore[union-attr]
        f, is_array = (self.pick(float_arrays), True) if float_arrays else self.array_slot()
        spec = f.spec or ArraySpec(("float32",))
        shape = [EXAMPLE_DIM if d is None else d for d in (spec.shape or (None,))]
        wrong = [d for d in ("float64", "float32", "float16") if d not in spec.dtypes]
        floats = [d for d in spec.dtypes if np.dtype(d).kind == "f"]
        if floats and spec.shape is not None and self.rng.integers(2):  # allowed dtype, one dimension too many
            dtype, shape = floats[0], [*shape, 2]
        else:
            dtype = wrong[0] if wrong else "float64"
        arr = self.rng.choice(np.array([np.nan, np.inf, -np.inf]), size=shape).astype(dtype)
        value = _nd(dtype, arr.shape, arr.tobytes())
        return self.with_field(f.name, _in_field(f, value) if is_array else value)

    def huge_declared_array(self) -> bytes:
        f, is_array = self.array_slot()
        dtype = f.spec.dtypes[0] if f.spec is not None else "float32"
        shape = self.pick([[10**9, 10], [10**9, 10**9], [2**31, 2**31, 4], [MAX_ARRAY_ELEMENTS + 1]])
        value = _nd(dtype, shape, self.rng.bytes(int(self.rng.integers(0, 64))))
        return self.with_field(f.name, _in_field(f, value) if is_array else value)

    def deep_nesting(self) -> bytes:
        depth = int(self.rng.integers(10_000, 12_001))
        variant = int(self.rng.integers(3))
        if variant == 0:
            return b"\x91" * depth + b"\xc0"
        if variant == 1:
            return b"\x81\xa1k" * depth + b"\xc0"
        head = b"\x83" + _pack("type") + _pack(self.cls.TYPE) + _pack("v") + _pack(self.cls.VERSION) + _pack("body")
        return head + b"\x81" + _pack(self.pick(self.fields).name) + b"\x91" * depth + b"\xc0"

    def oversized(self) -> bytes:
        variant = int(self.rng.integers(3))
        if variant == 2:  # just over the codec's cap
            return bytes(MAX_MESSAGE_BYTES + int(self.rng.integers(1, 1025)))
        size = int(self.rng.integers(LARGE_BYTES[0], LARGE_BYTES[1] - 4096))
        if variant == 1:
            return bytes(size)
        blob = bytes(size)
        strs = [f for f in self.fields if f.hint is str]
        if self.arrays:  # far more data than the declared shape holds
            f = self.pick(self.arrays)
            return self.with_field(f.name, _in_field(f, _nd(f.spec.dtypes[0], [EXAMPLE_DIM], blob)))  # type: ignore[union-attr]
        return self.with_field(self.pick(strs or self.typed).name, blob)


def malformed_payloads(rng: np.random.Generator, cls: type[Message] | None, n: int,
                       max_large: int = 2) -> Iterator[tuple[str, bytes]]:
    """``n`` (kind, payload) pairs, the kinds of :data:`KINDS` in turn, each refused by
    ``decode(payload, cls)``; at most ``max_large`` ``oversized`` ones (others: ``random-bytes``).
    ``cls`` None: a key without a request payload; every payload is then non-empty and no message."""
    maker = _Maker(rng, cls)
    large = 0
    for i in range(n):
        kind = KINDS[i % len(KINDS)]
        if kind == "oversized":
            if large >= max_large:
                kind = "random-bytes"
            else:
                large += 1
        yield kind, getattr(maker, kind.replace("-", "_"))()


# --------------------------------------------------------------------------- targets


@dataclass(frozen=True)
class FuzzTarget:
    """One key to fuzz: ``kind`` ``query`` (a queryable) or ``put`` (a subscriber); ``request`` its
    payload class (None: none expected); ``entry`` its KEY_TABLE name; ``reply`` a query's reply class."""

    key: str
    kind: str
    request: type[Message] | None
    service: str
    entry: str = ""
    reply: type[Message] | None = None

    @property
    def instance(self) -> str:
        """The instance a status key belongs to (``aba/<ns>/<service>/<id>/status``), else ``""``."""
        return self.key.split("/")[-2] if self.entry == "status" else ""


def _param_sets(spec: KeySpec, matcher_ids: Sequence[str],
                instances: Sequence[tuple[str, str]]) -> list[tuple[str, dict[str, str]]]:
    """(service, parameters) of each key the entry resolves to."""
    if not spec.params:
        return [(spec.pattern.split("/")[2], {})]
    if set(spec.params) == {"service", "id"}:
        return [(s, {"service": s, "id": i}) for s, i in instances]
    if spec.params == ("id",):
        service = spec.pattern.split("/")[2]
        ids = matcher_ids if service == "matcher" else [i for s, i in instances if s == service]
        return [(service, {"id": i}) for i in ids]
    raise ValueError(f"fuzz_targets does not know how to fill the parameters {spec.params} of key {spec.name}")


def fuzz_targets(keys: Keys, matcher_ids: Sequence[str], instances: Sequence[tuple[str, str]]) -> list[FuzzTarget]:
    """Every key a client can send to under ``keys``' namespace: each queryable of KEY_TABLE (one
    per matcher worker in ``matcher_ids``, one status key per (service, instance id) in
    ``instances``) as a query, each subscriber key as a put."""
    out = []
    for spec in KEY_TABLE:
        if spec.kind not in ("queryable", "subscriber"):
            continue
        kind = "query" if spec.kind == "queryable" else "put"
        request = spec.request if kind == "query" else spec.messages[0]
        for service, params in _param_sets(spec, matcher_ids, instances):
            out.append(FuzzTarget(keys.expr(spec, **params), kind, request, service, spec.name, spec.reply))
    return out


# --------------------------------------------------------------------------- processes


def _proc_status(pid: int) -> dict[str, str]:
    try:
        with open(f"/proc/{pid}/status") as f:
            return dict(line.rstrip("\n").split(":\t", 1) for line in f if ":\t" in line)
    except OSError:
        return {}


def _mib(status: Mapping[str, str], key: str) -> float | None:
    value = status.get(key, "").split()
    return round(int(value[0]) / 1024, 1) if value else None


def _start_time(pid: int) -> str:
    """The process's start time (clock ticks since boot): a reused pid has another one."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return ""


def _alive(pid: int, started: str) -> bool:
    state = _proc_status(pid).get("State", "Z")
    return not state.startswith(("Z", "X")) and bool(started) and _start_time(pid) == started


def _statuses(session: zenoh.Session, targets: Sequence[FuzzTarget], timeout_s: float) -> dict[str, ServiceStatus]:
    out = {}
    for t in targets:
        if t.instance:
            try:
                out[t.instance] = query(session, t.key, None, ServiceStatus, timeout=timeout_s)  # type: ignore[assignment]
            except (ServiceError, ProtocolError):
                continue
    return out


# --------------------------------------------------------------------------- sending


class _Liveliness:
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
class _Run:
    """What every send of one fuzz shares."""

    session: zenoh.Session
    per_key: int
    seed: int
    timeout_s: float
    max_large: int
    slots: threading.Semaphore
    alive: _Liveliness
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


def _served(run: _Run, target: FuzzTarget) -> bool:
    """Is the key served now? A query: any reply to an empty one (bounded); a put: a live token
    of its service."""
    if target.kind == "put":
        return run.alive.serves(target.service)
    try:
        return any(True for _ in run.session.get(target.key, timeout=min(1.0, run.timeout_s)))
    except Exception:
        return False


def _wait_served(run: _Run, target: FuzzTarget, stats: TargetStats) -> bool:
    """Wait, at most :attr:`_Run.outage_wait_s`, for the key to be served again; records the outage."""
    t0 = time.monotonic()
    while not _served(run, target):
        if time.monotonic() - t0 > run.outage_wait_s:
            stats.outages_s.append(round(time.monotonic() - t0, 1))
            return False
        time.sleep(0.1)
    stats.outages_s.append(round(time.monotonic() - t0, 1))
    return True


def _send_put(run: _Run, target: FuzzTarget, stats: TargetStats, kind: str, payload: bytes) -> None:
    try:
        run.session.put(target.key, payload, congestion_control=zenoh.CongestionControl.BLOCK)  # not dropped when queues are full
        stats.add(kind, "sent", "")
    except Exception as exc:  # a refused put is an outcome to count, not a reason to stop
        stats.add(kind, "send-error", f"{type(exc).__name__}: {exc}"[:200])
    run.advance()


def _send_query(run: _Run, target: FuzzTarget, kind: str, payload: bytes, outage: threading.Event) -> _Pending:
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


def _outage(run: _Run, target: FuzzTarget, outage: threading.Event) -> bool:
    """Did the key stop being served (a query found no queryable; a put's service has no token)?"""
    return outage.is_set() if target.kind == "query" else not run.alive.serves(target.service)


def _fuzz_target(run: _Run, target: FuzzTarget) -> TargetStats:
    """``per_key`` payloads to one target. When the key stops being served (a service's link to
    the hub dropped) sending pauses until it is back, so the payloads reach the service; a key not
    back within :attr:`_Run.outage_wait_s` is given up (``abandoned``, fewer sent)."""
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


# --------------------------------------------------------------------------- the run


@dataclass
class InstanceStats:
    """One service instance before and after the fuzz."""

    pid: int
    started: str
    rss_before_mb: float | None
    anon_before_mb: float | None = None  # RssAnon: the process's own heap and stacks
    shmem_before_mb: float | None = None  # RssShmem: mapped shared memory (Zenoh's, from its peers)
    rss_after_mb: float | None = None
    anon_after_mb: float | None = None
    shmem_after_mb: float | None = None
    peak_mb: float | None = None
    alive: bool = False
    rejected_before: int | None = None
    rejected_after: int | None = None
    pid_after: int | None = None  # the pid its status reply gave after (another one: it was restarted)
    liveliness_drops: int = 0  # times its own liveliness token went away during the fuzz (its link to the hub dropped)

    def to_json(self) -> dict[str, Any]:
        def growth(before: float | None, after: float | None) -> float | None:
            return None if before is None or after is None else round(after - before, 1)

        return {**dataclasses.asdict(self), "growth_mb": growth(self.rss_before_mb, self.rss_after_mb),
                "anon_growth_mb": growth(self.anon_before_mb, self.anon_after_mb),
                "shmem_growth_mb": growth(self.shmem_before_mb, self.shmem_after_mb)}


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


def _measure_before(pids: Mapping[str, int], statuses: Mapping[str, ServiceStatus]) -> dict[str, InstanceStats]:
    all_pids = {**{iid: s.pid for iid, s in statuses.items()}, **pids}
    out = {}
    for iid, pid in all_pids.items():
        st, proc = statuses.get(iid), _proc_status(pid)
        out[iid] = InstanceStats(pid, _start_time(pid), _mib(proc, "VmRSS"), _mib(proc, "RssAnon"),
                                 _mib(proc, "RssShmem"), rejected_before=sum(st.rejected.values()) if st else None)
    return out


def _measure_after(instances: Mapping[str, InstanceStats], statuses: Mapping[str, ServiceStatus],
                   drops: Mapping[str, int]) -> None:
    for iid, i in instances.items():
        i.liveliness_drops = drops.get(iid, 0)
        proc = _proc_status(i.pid)
        i.rss_after_mb, i.peak_mb = _mib(proc, "VmRSS"), _mib(proc, "VmHWM")
        i.anon_after_mb, i.shmem_after_mb = _mib(proc, "RssAnon"), _mib(proc, "RssShmem")
        i.alive = _alive(i.pid, i.started)
        st = statuses.get(iid)
        if st is not None:
            i.rejected_after, i.pid_after = sum(st.rejected.values()), st.pid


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
    alive = _Liveliness(session, targets[0].key.split("/")[1])
    try:
        statuses = _statuses(session, targets, timeout_s)
        instances = _measure_before(pids, statuses)
        results = []
        t0 = time.monotonic()
        with _progress(progress) as bar:
            task = bar.add_task("", total=per_key * len(targets))
            run = _Run(session, per_key, seed, timeout_s, max_large, threading.Semaphore(max(1, in_flight)), alive,
                       lambda: bar.advance(task))
            for target in targets:
                bar.update(task, description=target.key)
                results.append(_fuzz_target(run, target))
        wall = time.monotonic() - t0
        time.sleep(settle_s)
        drops, session_drops = split_drops(alive.drops, list(instances))
        _measure_after(instances, _statuses(session, targets, timeout_s), drops)
    finally:
        alive.close()
    return FuzzReport(seed, per_key, timeout_s, in_flight, wall, results, instances, session_drops)


def rss_mb(pid: int) -> float | None:
    """VmRSS of ``pid`` in MiB (None: no such process)."""
    return _mib(_proc_status(pid), "VmRSS")


__all__ = ["KINDS", "FuzzReport", "FuzzTarget", "InstanceStats", "TargetStats", "example_message", "fuzz",
           "fuzz_targets", "malformed_payloads", "rss_mb", "split_drops"]
