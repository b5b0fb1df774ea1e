"""The expert gateway's Zenoh adapter: answers FeedbackRequests with correspondence text.

``expert/feedback`` (FeedbackRequest → FeedbackReply). The backend is the ``oracle`` (a
simulated human from a correspondence file) or the ``terminal`` (a person at a prompt: run it in
your own terminal with ``aba expert --connect ...``). Every request and reply is published on
``expert/log`` for monitors, and requests are counted per episode.

Timeout and fallback: when the backend has not answered within ``--timeout`` seconds the reply
is sent anyway with ``timed_out=True`` and, as text, the description already in force
(``request.description``) or ``pass`` when there is none — so the robot keeps its current
correspondence (or, with ``pass``, ranks its candidates by proprioception alone) and goes on.
A backend that fails instead of answering (a terminal whose input closed) gets the same fallback.

Bounded: besides the service's own query slots (``--workers`` + ``--max-queued``, then ``busy``),
the questions still waiting for the backend — those whose asker got the fallback included, as a
person may still be typing — are at most as many; one more is answered ``busy``.
"""

from __future__ import annotations

import argparse
import threading
import time
from collections import Counter
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from pathlib import Path

from aba.runtime.service import RequestError, Service
from aba.runtime.transport import TransportConfig
from aba_proto import FeedbackReply, FeedbackRequest
from aba_proto.keys import SPEC

from .oracle import OracleExpert, load_correspondences
from .terminal import TerminalExpert


class ExpertService(Service):
    name = "expert"

    def __init__(self, transport: TransportConfig, namespace: str = "sim0", instance_id: str | None = None,
                 backend: OracleExpert | TerminalExpert | None = None, timeout_s: float = 30.0,
                 slow_ms: float = 0.0) -> None:
        super().__init__(transport, namespace, instance_id)
        self.slow_ms = float(slow_ms)  # fault injection: each answer takes this much longer (ms)
        self.backend = backend or OracleExpert(load_correspondences())
        self.timeout_s = timeout_s
        self.per_episode: Counter[str] = Counter()
        self._one_at_a_time = threading.Lock()  # one question at a time (a person answers one at a time)
        self._backlog: threading.BoundedSemaphore | None = None  # questions the backend has not answered yet

    def setup(self) -> None:
        self._backlog = threading.BoundedSemaphore(self.workers + self.max_queued)
        self._log = self.publisher(SPEC.expert_log)
        self.queryable(SPEC.expert_feedback, self._feedback)

    def extra_stats(self) -> dict[str, float]:
        return {"episodes": float(len(self.per_episode))}

    def _submit(self, req: FeedbackRequest) -> Future[str]:
        """Ask the backend in a daemon thread (a person who never answers must not keep the process alive)."""
        future: Future[str] = Future()
        backlog = self._backlog
        assert backlog is not None
        if not backlog.acquire(blocking=False):
            self.stats["busy"] += 1
            raise RequestError(f"{self.instance_id} is busy: {self.workers + self.max_queued} questions still wait "
                               "for the expert", code="busy")

        def work() -> None:
            try:
                with self._one_at_a_time:
                    try:
                        if self.slow_ms > 0:
                            time.sleep(self.slow_ms / 1e3)
                        future.set_result(self.backend.answer(req))
                    except BaseException as exc:  # EOFError from a closed terminal included
                        future.set_exception(exc)
            finally:
                backlog.release()

        threading.Thread(target=work, name="expert-answer", daemon=True).start()
        return future

    def _feedback(self, req: FeedbackRequest | None) -> FeedbackReply:
        assert req is not None
        t0 = time.monotonic()
        future = self._submit(req)  # RequestError "busy" when too many questions wait
        self.per_episode[req.episode_id] += 1
        self.stats["requests"] += 1
        self._log(req)
        try:
            text, timed_out = future.result(timeout=self.timeout_s), False
        except FutureTimeout:
            text, timed_out = (req.description or "pass"), True
            self.stats["timeouts"] += 1
            self.log.warning("expert did not answer %s within %.0f s; falling back to %r", req.request_id,
                             self.timeout_s, text)
        except Exception as exc:  # the backend failed (e.g. the terminal's input closed): same fallback
            text, timed_out = (req.description or "pass"), True
            self.stats["backend_errors"] += 1
            self.rejects.reject(self.keys.expert_feedback, f"expert backend failed: {type(exc).__name__}: {exc}")
        reply = FeedbackReply(req.request_id, text=text, expert=self.backend.name, timed_out=timed_out,
                              latency_s=time.monotonic() - t0)
        self._log(reply)
        return reply


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--expert", choices=("oracle", "terminal", "web"), default="oracle",
                        help="who answers (default oracle; web: a person in the browser console at --http)")
    parser.add_argument("--http", default="127.0.0.1:8765", metavar="HOST:PORT",
                        help="with --expert web: where the console listens (default 127.0.0.1:8765, loopback only; "
                             "port 0 picks a free one); its URL with the access token is printed at start")
    parser.add_argument("--expert-file", action="append", type=Path, default=[],
                        help="extra correspondence file (TOML/YAML) for the oracle, repeatable")
    parser.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for an answer before the fallback")
    parser.add_argument("--slow-ms", type=float, default=0.0,
                        help="fault injection: each answer takes this many milliseconds longer")


def build(args: argparse.Namespace, transport: TransportConfig) -> ExpertService:
    if args.timeout <= 0 or args.slow_ms < 0:
        raise ValueError("--timeout must be > 0 and --slow-ms >= 0")
    if args.expert == "web":
        from .web.service import WebExpertService  # the web stack only where it is used

        return WebExpertService(transport, args.namespace, args.instance_id, timeout_s=args.timeout, http=args.http,
                                slow_ms=args.slow_ms)
    backend = TerminalExpert() if args.expert == "terminal" else OracleExpert(load_correspondences(args.expert_file))
    return ExpertService(transport, args.namespace, args.instance_id, backend=backend, timeout_s=args.timeout,
                         slow_ms=args.slow_ms)
