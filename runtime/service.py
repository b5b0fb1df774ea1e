"""The runtime every service shares: session, liveliness token, status queryable, and
message handlers that validate at the edge and never crash on bad input.

A service subclasses :class:`Service`, declares its keys in :meth:`Service.setup` from the
entries of the key table (``aba_proto.keys.KEY_TABLE``: the entry gives the key, the message
classes and the delivery policy) with :meth:`Service.queryable` / :meth:`Service.subscriber` /
:meth:`Service.publisher`, and keeps its domain logic in plain objects the handlers call
(testable without Zenoh). Bad payloads are refused with a logged
reason — logged once per (key, reason), counted always — and queries get an ``ErrorReply``.

Back-pressure: a query handled on the service's thread pool takes one of ``workers +
max_queued`` slots (served or waiting for a pool thread) until its reply is out; a query that
finds every slot taken is answered at once with an ``ErrorReply`` of code ``busy`` (which
``aba_runtime.retry`` retries, on another instance when there is one), so a burst gets answers
or ``busy``, never an unbounded queue or a silent drop. Queries answered on Zenoh's callback
thread (``concurrent=False``: the status, the detector's score) queue in the transport, whose
flow control bounds them.
"""

from __future__ import annotations

import logging
import os
import re
import socket
import threading
import time
from collections import Counter
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any, TypeVar

import zenoh

from aba_proto import ErrorReply, Keys, Message, ProtocolError, ServiceStatus, decode, prepare
from aba_proto.keys import DEFAULT_NAMESPACE, SPEC, KeySpec, check_chunk
from aba_proto.timing import pack_service_time
from aba_runtime import __version__
from aba_runtime.rejects import RejectLog
from aba_runtime.signals import StopSignals
from aba_runtime.transport import TransportConfig, encoding, open_session

log = logging.getLogger(__name__)
M = TypeVar("M", bound=Message)


def default_instance_id(service: str) -> str:
    """``<service>-<host>-<pid>``: unique across containers (whose pids repeat) and processes."""
    host = re.sub(r"[^A-Za-z0-9_-]", "-", socket.gethostname())[:24].strip("-") or "host"
    return f"{service}-{host}-{os.getpid()}"


DEFAULT_MAX_QUEUED = 8
MAX_QUEUED_LIMIT = 10_000


def _read_request(query: zenoh.Query, request: type[Message] | None) -> Message | None:
    """The query's payload as ``request`` (None: the key takes none); ProtocolError if it is not."""
    if request is None:
        if query.payload is not None and len(query.payload.to_bytes()) > 0:
            raise ProtocolError("this key takes no request payload")
        return None
    if query.payload is None:
        raise ProtocolError(f"empty payload, expected {request.TYPE}")
    return decode(query.payload.to_bytes(), request)


def _reply_error(query: zenoh.Query, code: str, reason: str, field_path: str = "") -> None:
    """Refuse ``query`` with an :class:`ErrorReply` (its encoding declared)."""
    query.reply_err(ErrorReply(code=code, reason=reason, field_path=field_path).encode(), encoding=encoding(ErrorReply))


class Service:
    """Base class of a service process. Subclasses set ``name`` and override :meth:`setup`.

    ``workers``: queries served at once on the pool; ``max_queued``: queries accepted beyond
    those, waiting for a pool thread; one more is answered ``busy`` (see the module docstring)."""

    name: str = ""

    def __init__(self, transport: TransportConfig, namespace: str = DEFAULT_NAMESPACE, instance_id: str | None = None,
                 workers: int = 4, max_queued: int = DEFAULT_MAX_QUEUED) -> None:
        check_chunk(self.name, "service name")
        self.keys = Keys(namespace)
        self.instance_id = check_chunk(instance_id or default_instance_id(self.name), "instance id")
        self.transport = transport
        self.log = logging.getLogger(f"aba.{self.name}")
        self.rejects = RejectLog(self.log)
        self.stats: Counter[str] = Counter()  # counts, and service seconds per key (served_s:<key>)
        self.state = "starting"
        self._declared: list[Any] = []
        self._key_names: list[str] = []
        self.publishers: dict[str, zenoh.Publisher] = {}  # key → publisher, as declared
        self._stop = threading.Event()
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix=f"{self.name}-q")
        # the background publishers' one thread (started on the first put)
        self._outbox = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"{self.name}-outbox")
        self.workers = workers
        self._queries_lock = threading.Lock()
        self.set_max_queued(max_queued)
        self._t0 = time.monotonic()
        self.session: zenoh.Session | None = None

    def set_max_queued(self, max_queued: int) -> None:
        """Queries accepted beyond the ``workers`` being served (0: none wait); call before :meth:`start`."""
        if not 0 <= max_queued <= MAX_QUEUED_LIMIT:
            raise ValueError(f"max queued queries must be in [0, {MAX_QUEUED_LIMIT}], got {max_queued}")
        self.max_queued = max_queued
        self._slots = threading.BoundedSemaphore(self.workers + max_queued)
        self._queries_pending = 0  # queries holding a slot (in the pool's queue or being served)

    def _admit(self) -> bool:
        if not self._slots.acquire(blocking=False):
            return False
        with self._queries_lock:
            self._queries_pending += 1
        return True

    def _release(self) -> None:
        with self._queries_lock:
            self._queries_pending -= 1
        self._slots.release()

    # ------------------------------------------------------------------ subclass hooks
    def setup(self) -> None:
        """Declare keys and load resources. Called once the session is open."""

    def teardown(self) -> None:
        """Release resources. Called before the session closes."""

    def extra_stats(self) -> dict[str, float]:
        """Service-specific numbers for the status reply."""
        return {}

    # ------------------------------------------------------------------ declarations
    def _key(self, spec: KeySpec, kind: str, params: dict[str, str]) -> str:
        if spec.kind != kind:
            raise ValueError(f"key {spec.name} is a {spec.kind}, not a {kind}")
        return self.keys.expr(spec, **params)

    def queryable(self, spec: KeySpec, handler: Callable[[M | None], Message], concurrent: bool = True,
                  after_reply: Callable[[Message], None] | None = None, **params: str) -> None:
        """Answer queries on ``spec``'s key (``params``: its ``<service>``/``<id>``): decode the
        payload as the entry's request class (None: no payload expected), call ``handler``, reply
        with its message. Bad input and handler errors become an ``ErrorReply``; the service goes on.

        ``concurrent``: run the handler in the service's thread pool (a slow handler does not hold
        Zenoh's callback thread); False answers on that thread, which saves the hand-off to a pool
        thread (a wake-up on a busy core) for a handler that takes well under a millisecond.
        ``after_reply(reply)`` runs once the reply has gone out (e.g. publishing it for monitors,
        off the caller's critical path).
        """
        assert self.session is not None
        key = self._key(spec, "queryable", params)
        request = spec.request
        short = key.rsplit("/", 1)[-1]
        if request is not None:
            prepare(request)  # its decoders built now, not inside the first query's answer

        def answer(query: zenoh.Query) -> None:
            sent: Message | None = None
            t0 = time.perf_counter()
            with query:  # the reply is final only once the query object is dropped
                try:
                    reply = handler(_read_request(query, request))
                    payload = reply.encode()
                    # with the server timing (aba_proto.timing: decode, handler, encode), on this
                    # queryable's own key (a wildcard query learns who answered; access control checks it)
                    query.reply(key, payload, encoding=encoding(type(reply)),
                                attachment=pack_service_time(time.perf_counter() - t0))
                    sent = reply
                except ProtocolError as exc:
                    self.rejects.reject(key, str(exc))
                    _reply_error(query, "protocol", str(exc), exc.field)
                except RequestError as exc:
                    self.rejects.reject(key, str(exc))
                    _reply_error(query, exc.code, str(exc))
                except Exception as exc:  # a bug in a handler must not take the service down
                    self.log.exception("handler for %s failed", key)
                    _reply_error(query, "internal", f"{type(exc).__name__}: {exc}")
            if sent is None:
                return
            # service time: payload in → reply sent (decode, handler, encode, and the reply's hand-over)
            self.stats[f"served:{short}"] += 1
            self.stats[f"served_s:{short}"] += time.perf_counter() - t0
            if after_reply is not None:
                try:
                    after_reply(sent)
                except Exception:
                    self.log.exception("after-reply hook for %s failed", key)

        def answer_and_release(query: zenoh.Query) -> None:
            try:
                answer(query)
            finally:
                self._release()

        def on_query(query: zenoh.Query) -> None:
            if not concurrent:
                answer(query)
                return
            if not self._admit():
                self._busy(query, key, short)
                return
            try:
                self._pool.submit(answer_and_release, query)
            except RuntimeError:  # the pool is shut down: the service is stopping
                self._release()
                self._busy(query, key, short, "stopping")

        self._declared.append(self.session.declare_queryable(key, on_query))
        self._key_names.append(key)

    def _busy(self, query: zenoh.Query, key: str, short: str, why: str = "") -> None:
        """Answer ``busy`` at once, on Zenoh's callback thread (no work is queued for it)."""
        limit = self.workers + self.max_queued
        reason = why or f"{limit} queries in flight or queued (--workers {self.workers}, --max-queued {self.max_queued})"
        self.stats["busy"] += 1
        self.stats[f"busy:{short}"] += 1
        if self.stats["busy"] == 1:
            self.log.warning("%s: busy, refusing queries (%s); callers may retry", key, reason)
        with query:
            _reply_error(query, "busy", f"{self.instance_id} is busy: {reason}")

    def subscriber(self, spec: KeySpec, handler: Callable[[M], None], **params: str) -> None:
        """Receive samples on ``spec``'s key (one this service subscribes to); only payloads of the
        entry's message classes reach ``handler``."""
        self._subscribe(spec, self._key(spec, "subscriber", params), handler)

    def watch(self, spec: KeySpec, handler: Callable[[M], None], **params: str) -> None:
        """Follow another service's stream (``spec`` a publisher entry), as :meth:`subscriber` does."""
        self._subscribe(spec, self._key(spec, "publisher", params), handler)

    def _subscribe(self, spec: KeySpec, key: str, handler: Callable[[M], None]) -> None:
        assert self.session is not None
        message = spec.messages[0] if len(spec.messages) == 1 else spec.messages
        prepare(*spec.messages)

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                msg = decode(sample.payload.to_bytes(), message)
            except ProtocolError as exc:
                self.rejects.reject(str(sample.key_expr), str(exc))
                return
            try:
                handler(msg)
            except RequestError as exc:
                self.rejects.reject(str(sample.key_expr), str(exc))
            except Exception:
                self.log.exception("handler for %s failed", key)

        self._declared.append(self.session.declare_subscriber(key, on_sample))
        self._key_names.append(key)

    def publisher(self, spec: KeySpec, background: bool = False, **params: str) -> Callable[..., None]:
        """A function that publishes messages on ``spec``'s key, with the entry's delivery policy:
        ``block`` for a stream a consumer waits for sample by sample (the sim's observations) — a
        full transmission queue delays it instead of dropping it; ``drop`` (Zenoh's default for
        puts, which drops a sample it cannot queue within 1 ms) for monitors, which only want the
        newest. A controller waiting for a dropped observation would wait out its timeout.
        ``publish(msg, started)`` attaches the server timing (:mod:`aba_proto.timing`) of work that
        began at ``started`` (``time.perf_counter()``; the encoding counts as work).

        ``background``: the caller encodes, and the put itself runs on the service's one outbox
        thread, in order with every other background put (whatever the key), so a loop that
        publishes as it goes (the sim's steps) does not wait for Zenoh between its iterations;
        :meth:`close` sends what is queued before the session closes."""
        assert self.session is not None
        key = self._key(spec, "publisher", params)
        cc = zenoh.CongestionControl.BLOCK if spec.delivery == "block" else zenoh.CongestionControl.DROP
        pub = self.session.declare_publisher(key, congestion_control=cc)
        self._declared.append(pub)
        self._key_names.append(key)
        self.publishers[key] = pub
        kinds = spec.messages

        def publish(msg: Message, started: float | None = None) -> None:
            if not isinstance(msg, kinds):
                raise TypeError(f"{key} carries {', '.join(m.TYPE for m in kinds)}, not {type(msg).__name__}")
            payload, enc = msg.encode(), encoding(type(msg))
            # the work on msg began at ``started`` (time.perf_counter()): its server timing goes along
            attachment = None if started is None else pack_service_time(time.perf_counter() - started)
            if background:
                self._outbox.submit(self._put, pub, key, payload, enc, attachment)
            else:
                pub.put(payload, encoding=enc, attachment=attachment)

        return publish

    def _put(self, pub: zenoh.Publisher, key: str, payload: bytes, enc: zenoh.Encoding,
             attachment: bytes | None) -> None:
        try:
            pub.put(payload, encoding=enc, attachment=attachment)
        except Exception:  # the session closing under it, or Zenoh refusing: logged, the service goes on
            self.log.exception("publishing on %s failed", key)

    # ------------------------------------------------------------------ lifecycle
    def status(self) -> ServiceStatus:
        stats = {k: float(v) for k, v in self.stats.items()}
        for k, total in list(stats.items()):
            if k.startswith("served_s:"):
                name = k.partition(":")[2]
                stats[f"served_mean_ms:{name}"] = 1e3 * total / max(1.0, stats.get(f"served:{name}", 0.0))
        stats["queries_pending"] = float(self._queries_pending)
        stats["queries_limit"] = float(self.workers + self.max_queued)
        stats.update(self.extra_stats())
        return ServiceStatus(
            service=self.name, instance_id=self.instance_id, state=self.state, pid=os.getpid(),
            uptime_s=time.monotonic() - self._t0, version=__version__, keys=list(self._key_names),
            stats=stats, rejected=dict(self.rejects.counts),
        )

    def start(self) -> None:
        """Open the session, run :meth:`setup`, then announce liveliness. A setup that fails
        closes what it opened (the session's threads would keep the process alive) and raises."""
        self.session = open_session(self.transport)
        try:
            self.queryable(SPEC.status, lambda _msg: self.status(), concurrent=False, service=self.name,
                           id=self.instance_id)
            self.setup()
        except BaseException:
            try:
                self.close()
            except Exception:  # the setup's own error is the one to report
                self.log.exception("closing after a failed start failed")
            raise
        self.state = "ready"
        self._token = self.session.liveliness().declare_token(self.keys.alive(self.name, self.instance_id))
        self.log.info("%s ready as %s (pid %d)", self.name, self.instance_id, os.getpid())

    def stop(self) -> None:
        self._stop.set()

    def close(self) -> None:
        self.state = "stopping"
        try:
            self.teardown()
        finally:
            self._outbox.shutdown(wait=True)  # what was published goes out before the publishers go
            if getattr(self, "_token", None) is not None:
                self._token.undeclare()
            for d in self._declared:
                try:
                    d.undeclare()
                except Exception:  # already gone with the session
                    log.debug("undeclare failed", exc_info=True)
            self._pool.shutdown(wait=False, cancel_futures=True)
            if self.session is not None:
                self.session.close()

    def run_forever(self, max_seconds: float | None = None, signals: StopSignals | None = None) -> None:
        """Block until SIGTERM/SIGINT, :meth:`stop` (or ``max_seconds``), then close cleanly.
        ``signals``: handlers installed earlier (a signal that came before this call still counts)."""
        signals = signals or StopSignals()
        deadline = None if max_seconds is None else time.monotonic() + max_seconds
        try:
            while not (signals.received or self._stop.is_set()):
                if deadline is not None and time.monotonic() > deadline:
                    break
                time.sleep(0.2)
        finally:
            self.close()


class RequestError(Exception):
    """A well-formed request that the service cannot serve (e.g. unknown condition)."""

    def __init__(self, reason: str, code: str = "bad-request") -> None:
        super().__init__(reason)
        self.code = code
