"""Zenoh session configuration: the one place that builds configs for every process.

Two set-ups:

* **Embedded default** — ``aba up`` opens a small Python session in *router* mode (the hub) that
  listens on ``tcp/127.0.0.1:<port>``. Every service, and the controller's session, attaches to
  it as a *peer* that also listens on ``tcp/127.0.0.1:0`` (an ephemeral loopback port) with
  gossip scouting on (:func:`peer_config`): the hub tells each peer the others' loopback
  locators, the peers link directly, and data (e.g. a 74 KB MatchRequest) goes one hop, peer to
  peer, instead of through the hub's Python process. Multicast scouting stays off, gossip only
  runs over the links already open, every locator is 127.0.0.1, so nothing leaves loopback and
  parallel runs on other ports never see each other. Two traps this avoids: a peer *without* a
  listen endpoint does not receive other leaves' data, and a hub without gossip does not route
  between peers at all (measured: 0 of 2000 queries answered). A *client* still works beside the
  peers (the hub routes for it), which is what ``--connect`` to a running system uses.
* **External router** — clients attached to a ``zenohd`` (compose, several machines):
  ``--connect tcp/zenohd:7447``. No peer links there: a loopback locator means nothing on
  another machine or container.
"""

from __future__ import annotations

import json
import socket
from dataclasses import dataclass, field

import zenoh

DEFAULT_PORT = 7447
LOOPBACK = "127.0.0.1"


class TransportError(RuntimeError):
    """A session could not be opened (bad endpoint, port in use, router unreachable)."""


def tcp_endpoint(host: str, port: int) -> str:
    return f"tcp/{host}:{port}"


@dataclass(frozen=True)
class TransportConfig:
    """How a process joins the Zenoh network.

    mode: ``client`` (attach to a router), ``peer`` or ``router``; connect/listen: Zenoh endpoint
    strings such as ``tcp/127.0.0.1:7447``.
    """

    mode: str = "client"
    connect: tuple[str, ...] = (tcp_endpoint(LOOPBACK, DEFAULT_PORT),)
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = False
    gossip: bool = False  # gossip scouting over the open links (peers and the hub of peer links)
    extra: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.mode not in ("client", "peer", "router"):
            raise ValueError(f"mode must be client, peer or router, not {self.mode!r}")
        for ep in (*self.connect, *self.listen):
            proto, _, addr = ep.partition("/")
            if proto not in ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream") or not addr:
                raise ValueError(f"bad Zenoh endpoint {ep!r}: expected e.g. tcp/127.0.0.1:7447")
        if self.mode == "client" and not self.connect:
            raise ValueError("a client needs at least one --connect endpoint")

    def to_zenoh(self) -> zenoh.Config:
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        gossip = self.mode != "client" and (self.gossip or self.multicast_scouting)
        conf.insert_json5("scouting/gossip/enabled", json.dumps(gossip))
        conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        for path, value in self.extra.items():
            conf.insert_json5(path, value)
        return conf


PEER_LISTEN = tcp_endpoint(LOOPBACK, 0)  # a peer's own loopback listener, port chosen by the OS


def hub_config(port: int = DEFAULT_PORT, host: str = LOOPBACK) -> TransportConfig:
    """The embedded hub: a router session listening on loopback, gossiping so its peers link directly."""
    return TransportConfig(mode="router", connect=(), listen=(tcp_endpoint(host, port),), gossip=True)


def peer_config(*endpoints: str) -> TransportConfig:
    """A peer of the embedded hub: attaches to it, listens on an ephemeral loopback port and links
    directly to the other peers it learns of by gossip (module docstring)."""
    return TransportConfig(mode="peer", connect=tuple(endpoints) or (tcp_endpoint(LOOPBACK, DEFAULT_PORT),),
                           listen=(PEER_LISTEN,), gossip=True)


def client_config(*endpoints: str) -> TransportConfig:
    """A client attached to the hub or an external router."""
    return TransportConfig(mode="client", connect=tuple(endpoints) or (tcp_endpoint(LOOPBACK, DEFAULT_PORT),))


def port_is_free(port: int, host: str = LOOPBACK) -> bool:
    """True when ``host:port`` can be bound for TCP right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def free_port(host: str = LOOPBACK) -> int:
    """An ephemeral TCP port on ``host`` that was free a moment ago (for tests)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def open_session(tc: TransportConfig) -> zenoh.Session:
    """Open a session; a port already in use or an unreachable router gives a clear TransportError."""
    for ep in tc.listen:
        proto, _, addr = ep.partition("/")
        host, _, port = addr.rpartition(":")
        if proto == "tcp" and port.isdigit() and int(port) != 0 and not port_is_free(int(port), host or LOOPBACK):
            raise TransportError(f"port {port} on {host} is already in use (another `aba up`?); choose another with --port")
    try:
        return zenoh.open(tc.to_zenoh())
    except Exception as exc:  # zenoh raises ZError with the reason as text
        where = ", ".join(tc.listen or tc.connect)
        raise TransportError(f"cannot open a Zenoh {tc.mode} session on {where}: {exc}") from None
