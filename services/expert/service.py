"""The expert gateway's Zenoh adapter: serves :class:`~services.expert.gateway.Gateway` on
``expert/feedback`` (FeedbackRequest → FeedbackReply) and publishes every question and reply on
``expert/log`` for monitors. With the web console, it also follows the sim's episode summaries
(each episode's outcome in the console) and serves the console over HTTP.

:func:`make_gateway` builds the gateway the flags (or ``aba expert``'s options) ask for.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from aba_proto.keys import SPEC
from aba_runtime.service import Service
from aba_runtime.transport import TransportConfig

from .gateway import Gateway, default_memory_path
from .memory import CorrespondenceMemory
from .oracle import OracleExpert, load_correspondences
from .proposals import default_proposer
from .terminal import TerminalExpert

BACKENDS = ("oracle", "terminal", "web")


class ExpertService(Service):
    name = "expert"

    def __init__(self, transport: TransportConfig, namespace: str = "sim0", instance_id: str | None = None,
                 gateway: Gateway | None = None, web: object | None = None) -> None:
        """``web``: the console's :class:`~services.expert.web.app.WebServer` when the console answers."""
        super().__init__(transport, namespace, instance_id)
        self.gateway = gateway or Gateway()
        self.web = web

    def setup(self) -> None:
        # the questions waiting for the backend are bounded as the service's own query slots are
        self.gateway.set_max_waiting(self.workers + self.max_queued)
        self.gateway.on_log = self.publisher(SPEC.expert_log)
        self.gateway.on_error = lambda why: self.rejects.reject(self.keys.expert_feedback, why)
        self.queryable(SPEC.expert_feedback, self._answer)
        self.gateway.start()
        if self.web is not None:
            self.watch(SPEC.sim_episode, self.web.console.on_episode)  # type: ignore[attr-defined]
            self.web.start()  # type: ignore[attr-defined]
            if self.web.host not in ("127.0.0.1", "localhost", "::1"):  # type: ignore[attr-defined]
                self.log.warning("the console listens on %s, beyond this machine: anyone with the URL's token can "
                                 "answer; plain HTTP, so put it behind TLS on an untrusted network",
                                 self.web.host)  # type: ignore[attr-defined]
            self.log.info("expert console: %s", self.web.url)  # type: ignore[attr-defined]

    def _answer(self, req: object) -> object:
        assert req is not None
        return self.gateway.answer(req)  # type: ignore[arg-type]

    def teardown(self) -> None:
        if self.web is not None:
            self.web.stop()  # type: ignore[attr-defined]
        self.gateway.close()

    def extra_stats(self) -> dict[str, float]:
        out = {**{k: float(v) for k, v in self.gateway.stats.items()}, "episodes": float(len(self.gateway.per_episode))}
        if self.web is not None:
            out["console_port"] = float(self.web.port)  # type: ignore[attr-defined]
        return out


def make_gateway(expert: str = "oracle", expert_files: list[Path] | None = None, timeout_s: float = 30.0,
                 slow_ms: float = 0.0, memory: Path | None = None, no_memory: bool = False,
                 checkpoints: Path = Path("checkpoints"), proposals: bool = True, confirm_proposals: bool = False,
                 http: str | None = None) -> tuple[Gateway, object | None]:
    """The gateway for ``expert`` (oracle, terminal or web) and, for web, its console's server on
    ``http``; ``ValueError`` names a bad value, ``MemoryFileError`` a memory file that cannot be used."""
    if expert not in BACKENDS:
        raise ValueError(f"--expert {expert!r}: choose {', '.join(BACKENDS)}")
    if timeout_s <= 0 or slow_ms < 0:
        raise ValueError("--timeout must be > 0 and --slow-ms >= 0")
    if confirm_proposals and (expert != "oracle" or not proposals):
        raise ValueError("--confirm-proposals is an oracle mode and needs proposals (no --no-proposals)")
    path = None if no_memory else (memory if memory is not None else
                                   (default_memory_path() if expert != "oracle" else None))
    store = None if path is None else CorrespondenceMemory(path)
    proposer = default_proposer(checkpoints) if proposals else None
    web = None
    if expert == "web":
        from .web.app import (  # the web stack only where it is used
            DEFAULT_HTTP,
            TOKEN_ENV,
            WebServer,
            parse_http,
        )
        from .web.console import Console

        host, port = parse_http(http or DEFAULT_HTTP)
        backend: object = Console(timeout_s=timeout_s, checkpoints=checkpoints)
        backend.memory = store  # type: ignore[attr-defined]
        web = WebServer(backend, host, port, os.environ.get(TOKEN_ENV) or None)  # type: ignore[arg-type]
    elif expert == "terminal":
        backend = TerminalExpert()
    else:
        backend = OracleExpert(load_correspondences(expert_files or []), confirm_proposals=confirm_proposals)
    gateway = Gateway(backend, timeout_s=timeout_s, slow_ms=slow_ms, memory=store,  # type: ignore[arg-type]
                      proposer=proposer, concurrent=expert == "web")
    return gateway, web


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--expert", choices=BACKENDS, default="oracle",
                        help="who answers (default oracle; web: a person in the browser console at --http)")
    parser.add_argument("--http", default="127.0.0.1:8765", metavar="HOST:PORT",
                        help="with --expert web: where the console listens (default 127.0.0.1:8765, loopback only; "
                             "port 0 picks a free one); its URL with the access token is printed at start")
    parser.add_argument("--expert-file", action="append", type=Path, default=[],
                        help="extra correspondence file (TOML/YAML) for the oracle, repeatable")
    parser.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for an answer before the fallback")
    parser.add_argument("--slow-ms", type=float, default=0.0,
                        help="fault injection: each answer takes this many milliseconds longer")
    parser.add_argument("--memory", type=Path, default=None, metavar="FILE",
                        help="remember the descriptions given, per task and object, in this SQLite file (default: "
                             f"for a person (terminal, web) {default_memory_path()}; for the oracle none)")
    parser.add_argument("--no-memory", action="store_true", help="remember nothing (overrides --memory)")
    parser.add_argument("--checkpoints", type=Path, default=Path("checkpoints"),
                        help="checkpoints (one folder per task): their mask indexes are the ID side of proposals")
    parser.add_argument("--no-proposals", action="store_true", help="propose no descriptions")
    parser.add_argument("--confirm-proposals", action="store_true",
                        help="the oracle confirms a proposal only when it matches its correspondence file, and "
                             "otherwise answers its own text (to measure the proposals)")


def build(args: argparse.Namespace, transport: TransportConfig) -> ExpertService:
    gateway, web = make_gateway(args.expert, args.expert_file, args.timeout, args.slow_ms, args.memory, args.no_memory,
                                args.checkpoints, not args.no_proposals, args.confirm_proposals, args.http)
    svc = ExpertService(transport, args.namespace, args.instance_id, gateway=gateway, web=web)
    if gateway.memory is not None:
        svc.log.info("correspondence memory: %s (%d entries)", gateway.memory.path or "in memory",
                     len(gateway.memory.entries()))
    return svc
