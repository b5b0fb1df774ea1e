"""The expert gateway with the web console as its backend.

Besides ``expert/feedback`` it subscribes to the simulator's episode summaries (each episode's
outcome in the console), and serves the console over
HTTP on ``--http`` (127.0.0.1 by default) with a random token, printed in the URL as Jupyter does
(or ``$ABA_EXPERT_TOKEN``, so that ``aba up`` knows it and a restarted gateway keeps it). Several
questions may wait at once (one per controller): the person picks which to answer.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import zenoh

from aba.runtime.transport import TransportConfig
from aba_proto import EpisodeSummary, FeedbackReply, FeedbackRequest
from aba_proto.codec import Message, ProtocolError, decode
from aba_proto.keys import SPEC, KeySpec

from ..service import ExpertService
from .app import WebServer
from .console import Console

TOKEN_ENV = "ABA_EXPERT_TOKEN"
DEFAULT_HTTP = "127.0.0.1:8765"
log = logging.getLogger(__name__)
M = TypeVar("M", bound=Message)


def parse_http(value: str) -> tuple[str, int]:
    """``HOST:PORT`` (or ``:PORT``, ``PORT``; IPv6 as ``[::1]:PORT``) → (host, port); ValueError names the problem."""
    host, sep, port = value.rpartition(":")
    if not sep:
        host, port = "", value
    host = host.strip("[]") or "127.0.0.1"
    try:
        n = int(port)
    except ValueError:
        raise ValueError(f"--http {value!r}: expected HOST:PORT, e.g. {DEFAULT_HTTP}") from None
    if not 0 <= n <= 65535:
        raise ValueError(f"--http {value!r}: port must be in 0..65535")
    return host, n


class WebExpertService(ExpertService):
    """The gateway answering through the web console (module docstring)."""

    def __init__(self, transport: TransportConfig, namespace: str = "sim0", instance_id: str | None = None,
                 timeout_s: float = 30.0, http: str = DEFAULT_HTTP, token: str | None = None,
                 slow_ms: float = 0.0, checkpoints: Path | None = None) -> None:
        self.console = Console(timeout_s=timeout_s, checkpoints=checkpoints)
        super().__init__(transport, namespace, instance_id, backend=self.console, timeout_s=timeout_s,  # type: ignore[arg-type]
                         slow_ms=slow_ms, concurrent=True)  # the console shows every waiting question
        host, port = parse_http(http)
        self.web = WebServer(self.console, host, port, token or os.environ.get(TOKEN_ENV) or None)

    def setup(self) -> None:
        super().setup()
        self.console.memory = getattr(self, "memory", None)  # the gateway's (--memory / --no-memory)
        self._watch(SPEC.sim_episode, EpisodeSummary, self.console.on_episode)
        self.web.start()
        if self.web.host not in ("127.0.0.1", "localhost", "::1"):
            log.warning("the console listens on %s, beyond this machine: anyone with the URL's token can answer; "
                        "plain HTTP, so put it behind TLS on an untrusted network", self.web.host)
        log.info("expert console: %s", self.web.url)

    def _feedback(self, req: FeedbackRequest | None) -> FeedbackReply:
        """The gateway's answer, with the console told when the question came (its countdown is the
        gateway's) and of the answers the gateway gave from its memory without asking."""
        if req is not None:
            self.console.arrived(req.request_id)
        reply = super()._feedback(req)
        if req is not None and reply.expert == "memory":
            self.console.answered_by_gateway(req, reply.text, "memory")
        return reply

    def _watch(self, spec: KeySpec, message: type[M], handler: Callable[[M], None]) -> None:
        """Subscribe to another service's stream (the base class subscribes to this service's own keys)."""
        assert self.session is not None
        key = self.keys.expr(spec)

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                msg = decode(sample.payload.to_bytes(), message)
            except ProtocolError as exc:
                self.rejects.reject(key, str(exc))
                return
            try:
                handler(msg)
            except Exception:
                self.log.exception("console handler for %s failed", key)

        self._declared.append(self.session.declare_subscriber(key, on_sample))
        self._key_names.append(key)

    def teardown(self) -> None:
        self.web.stop()
        super().teardown()

    def extra_stats(self) -> dict[str, float]:
        return {**super().extra_stats(), "console_port": float(self.web.port)}
