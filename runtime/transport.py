"""Zenoh session configuration: the one place that builds configs for every process.

Two set-ups:

* **Embedded default** — ``aba up`` opens a small Python session in *router* mode (the hub) that
  listens on ``tcp/127.0.0.1:<port>``; every service attaches to it as a *client*. Multicast and
  gossip scouting are off, endpoints are explicit, so nothing leaves loopback and parallel test
  runs on other ports never see each other. (A *peer* without a listen endpoint attached to a hub
  does not receive other leaves' data — clients avoid that trap.)
* **External router** — the same client config pointed at a ``zenohd`` (compose, several
  machines): ``--connect tcp/zenohd:7447``.

Every process also gets the same layout of Zenoh's internal runtimes (:data:`ZENOH_RUNTIME`).
"""

from __future__ import annotations

import functools
import json
import logging
import os
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from aba_proto import Message, encoding_of

DEFAULT_PORT = 7447
LOOPBACK = "127.0.0.1"
log = logging.getLogger(__name__)
#: seconds a service (``--connect-wait``) or ``aba up --router`` waits for its router at start: a
#: router that comes up after its services (compose starts them together) is found without a restart
DEFAULT_CONNECT_WAIT_S = 60.0

#: Zenoh's runtime layout (RON, the ``ZENOH_RUNTIME`` environment variable, read once per process
#: when Zenoh starts its first runtime): the ``net`` runtime (among its tasks: one timeout task per
#: query) and the acceptor are handed over to the two ``rx`` threads, which are awake anyway while
#: replies come in, instead of waking threads of their own on every query (``aba bench aba``
#: records the layout it ran with). An explicit, non-empty ``ZENOH_RUNTIME`` is left alone.
ZENOH_RUNTIME = "(net: (handover: rx), acc: (handover: rx))"


def use_runtime_layout() -> str:
    """Set ``ZENOH_RUNTIME`` to :data:`ZENOH_RUNTIME` unless the user chose one; the value in force.
    Runs on import of this module, so the processes the launcher starts inherit it too."""
    if not os.environ.get("ZENOH_RUNTIME", "").strip():
        os.environ["ZENOH_RUNTIME"] = ZENOH_RUNTIME
    return os.environ["ZENOH_RUNTIME"]


use_runtime_layout()


class TransportError(RuntimeError):
    """A session could not be opened (bad endpoint, port in use, router unreachable)."""


#: the environment variable naming a process's credentials file (see :func:`load_credentials`)
CREDENTIALS_ENV = "ABA_ZENOH_CREDENTIALS"
#: the environment variable naming the CA certificate (PEM) a client verifies a TLS router with
TLS_CA_ENV = "ABA_ZENOH_TLS_CA"
#: the role each service's credentials belong to under access control (``deploy/zenohd.json5``);
#: controllers (``aba rollout``, ``aba lab eval``, the launcher) are ``brain`` too, tools ``monitor``
ROLES = {"sim": "robot", "policy": "brain", "detector": "brain", "matcher": "brain", "expert": "expert"}


@dataclass(frozen=True)
class Credentials:
    """A Zenoh user name and password (``transport/auth/usrpwd``), read from a file; never printed."""

    user: str
    password: str = field(repr=False)


def load_credentials(path: str | os.PathLike[str]) -> Credentials:
    """One line ``user:password`` (the format of the router's ``dictionary_file``). A missing,
    unreadable or malformed file raises ``ValueError`` naming the file and what is wrong."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise ValueError(f"credentials file {path}: cannot read it ({exc.strerror or exc})") from None
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if len(lines) != 1 or ":" not in lines[0]:
        raise ValueError(f"credentials file {path}: expected one line 'user:password'")
    user, _, password = lines[0].partition(":")
    if not user or not password:
        raise ValueError(f"credentials file {path}: the user name and the password must both be non-empty")
    return Credentials(user, password)


def check_tls_ca(path: str | os.PathLike[str]) -> str:
    """``path`` when it is a readable PEM certificate; else ``ValueError`` naming the file."""
    try:
        head = Path(path).read_bytes()[:4096]
    except OSError as exc:
        raise ValueError(f"TLS CA certificate {path}: cannot read it ({exc.strerror or exc})") from None
    if b"-----BEGIN CERTIFICATE-----" not in head:
        raise ValueError(f"TLS CA certificate {path}: not a PEM certificate")
    return str(path)


def env_tls_ca() -> str | None:
    """The CA certificate named by ``$ABA_ZENOH_TLS_CA`` (checked), or None when unset."""
    path = os.environ.get(TLS_CA_ENV, "").strip()
    return check_tls_ca(path) if path else None


def env_credentials() -> Credentials | None:
    """The credentials named by ``$ABA_ZENOH_CREDENTIALS``, or None when it is unset or empty."""
    path = os.environ.get(CREDENTIALS_ENV, "").strip()
    return load_credentials(path) if path else None


def tcp_endpoint(host: str, port: int) -> str:
    return f"tcp/{host}:{port}"


@dataclass(frozen=True)
class TransportConfig:
    """How a process joins the Zenoh network.

    mode: ``client`` (attach to a router), ``peer`` or ``router``; connect/listen: Zenoh endpoint
    strings such as ``tcp/127.0.0.1:7447``.

    shared_memory: Zenoh's shared-memory transport (``transport/shared_memory/enabled``), on as in
    Zenoh's defaults: between processes on one host, its transport optimisation moves every put,
    query and reply above 3 KB (images: observations, match requests) into shared memory and sends
    only a reference over the link. Off, those payloads go through the link's queues, where Zenoh
    drops a publication it cannot queue within 1 ms on a busy machine. ``extra`` entries (Zenoh
    config paths → JSON5 values) are applied last and can override anything.
    """

    mode: str = "client"
    connect: tuple[str, ...] = (tcp_endpoint(LOOPBACK, DEFAULT_PORT),)
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = False
    shared_memory: bool = True
    extra: dict[str, str] = field(default_factory=dict)
    credentials: Credentials | None = None
    tls_ca: str | None = None  # CA certificate (PEM) a client verifies a tls/ router with
    #: seconds a client keeps trying (with back-off) while no router is reachable at start; 0: fail at once
    connect_wait_s: float = 0.0

    def __post_init__(self) -> None:
        if self.mode not in ("client", "peer", "router"):
            raise ValueError(f"mode must be client, peer or router, not {self.mode!r}")
        if not 0.0 <= self.connect_wait_s <= 86_400:
            raise ValueError(f"connect wait must be in [0, 86400] s, not {self.connect_wait_s!r}")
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
        conf.insert_json5("scouting/gossip/enabled", json.dumps(self.mode != "client" and self.multicast_scouting))
        conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        conf.insert_json5("transport/shared_memory/enabled", json.dumps(self.shared_memory))
        if self.credentials is not None:
            conf.insert_json5("transport/auth/usrpwd/user", json.dumps(self.credentials.user))
            conf.insert_json5("transport/auth/usrpwd/password", json.dumps(self.credentials.password))
        if self.tls_ca is not None:
            conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(self.tls_ca))
        for path, value in self.extra.items():
            conf.insert_json5(path, value)
        return conf


def hub_config(port: int = DEFAULT_PORT, host: str = LOOPBACK) -> TransportConfig:
    """The embedded hub: a router session listening on loopback."""
    return TransportConfig(mode="router", connect=(), listen=(tcp_endpoint(host, port),))


def client_config(*endpoints: str, credentials: Credentials | None = None, tls_ca: str | None = None) -> TransportConfig:
    """A client attached to the hub or an external router; ``credentials`` (default: those named by
    ``$ABA_ZENOH_CREDENTIALS``, if any) authenticate it to a router with access control, ``tls_ca``
    (default ``$ABA_ZENOH_TLS_CA``) is the CA it verifies a ``tls/`` router's certificate with."""
    return TransportConfig(mode="client", connect=tuple(endpoints) or (tcp_endpoint(LOOPBACK, DEFAULT_PORT),),
                           credentials=credentials if credentials is not None else env_credentials(),
                           tls_ca=tls_ca if tls_ca is not None else env_tls_ca())


def port_is_free(port: int, host: str = LOOPBACK) -> bool:
    """True when ``host:port`` can be bound for TCP right now. With ``SO_REUSEADDR``, as Zenoh's
    listener binds: the connections a restarted hub's predecessor left in TIME_WAIT do not hold
    the port, a listening socket does."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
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


#: the ids of the router-mode sessions this process opened (the embedded hub): a router has no
#: router of its own, so :func:`has_router` says True for them
_ROUTER_ZIDS: set[str] = set()
#: a client session's id → the endpoints it connects to (what :func:`link_lost` probes)
_CONNECT: dict[str, tuple[str, ...]] = {}
#: a session's id → the user (role) it authenticated as, for errors that access control may explain
_USER: dict[str, str] = {}


@functools.cache
def encoding(cls: type[Message]) -> zenoh.Encoding:
    """The Zenoh encoding every payload of ``cls`` is sent with (:func:`aba_proto.encoding_of`)."""
    return zenoh.Encoding(encoding_of(cls))


def session_user(session: zenoh.Session) -> str | None:
    """The user name this process opened ``session`` with, or None (no credentials, or not ours)."""
    try:
        return _USER.get(str(session.info.zid()))
    except Exception:
        return None


def has_router(session: zenoh.Session) -> bool:
    """Is this session connected to a router now (or a router itself)? True when that cannot be told."""
    try:
        info = session.info
        return str(info.zid()) in _ROUTER_ZIDS or bool(list(info.routers_zid()))
    except Exception:
        return True


#: what a controller's error says when its own session had no router at the time (a partition, a
#: router down): the failure is its link's, not the service's it was waiting for
LINK_LOST = "this controller lost its link to the router (no router connected)"


def link_lost(session: zenoh.Session, probe_timeout: float = 2.0) -> bool:
    """Has this session lost its router? Yes when Zenoh says it has none, or when no router
    accepts a TCP connection at the endpoints the session was opened with: a query in flight
    when the link went down can keep Zenoh's view of the router for a minute or more (measured:
    two 30 s query timeouts in a row after a partition, with ``routers_zid`` still listing it).
    False for a router session, and when it cannot be told."""
    if not has_router(session):
        return True
    try:
        endpoints = _CONNECT.get(str(session.info.zid()), ())
    except Exception:
        return False
    return router_reachable(endpoints, probe_timeout) is False


def _host_port(endpoint: str) -> tuple[str, int] | None:
    """(host, port) of a ``tcp/``, ``tls/``, ``ws/`` endpoint (IPv6 in brackets), else None."""
    proto, _, addr = endpoint.partition("/")
    addr = addr.split("#", 1)[0].split("?", 1)[0]
    host, _, port = addr.rpartition(":")
    if proto not in ("tcp", "tls", "ws") or not port.isdigit():
        return None
    return host.strip("[]") or LOOPBACK, int(port)


def router_reachable(endpoints: tuple[str, ...], timeout: float = 2.0) -> bool | None:
    """Does anything accept a TCP connection at one of ``endpoints``? None when none of them is a
    TCP-based endpoint (it cannot be told). Tells "no router there (yet)" from "a router there
    refused this session" (credentials, certificate), which must not be retried."""
    probed = False
    for ep in endpoints:
        hp = _host_port(ep)
        if hp is None:
            continue
        probed = True
        try:
            with socket.create_connection(hp, timeout=timeout):
                return True
        except OSError:
            continue
    return None if not probed else False


def open_session(tc: TransportConfig, sleep: Callable[[float], None] = time.sleep,
                 clock: Callable[[], float] = time.monotonic) -> zenoh.Session:
    """Open a session; a port already in use or an unreachable router gives a clear TransportError.

    A client whose router is not reachable (nothing accepts a connection at its endpoints) tries
    again with back-off (0.5 s doubling to 5 s, each retry logged) for ``tc.connect_wait_s``; a
    router that is there but refuses the session (wrong credentials, an unknown certificate) is an
    error, named, once a second try 0.5 s later is refused too (a router still starting accepts
    connections before it opens sessions)."""
    for ep in tc.listen:
        proto, _, addr = ep.partition("/")
        host, _, port = addr.rpartition(":")
        if proto == "tcp" and port.isdigit() and int(port) != 0 and not port_is_free(int(port), host or LOOPBACK):
            raise TransportError(f"port {port} on {host} is already in use (another `aba up`?); choose another with --port")
    layout = use_runtime_layout()
    where = ", ".join(tc.listen or tc.connect)
    t0, attempt, refused = clock(), 0, 0
    while True:
        attempt += 1
        try:
            session = zenoh.open(tc.to_zenoh())
        except Exception as exc:  # zenoh raises ZError with the reason as text
            error = exc
        except BaseException as exc:  # a Rust panic (pyo3's PanicException), e.g. from a bad ZENOH_RUNTIME
            if isinstance(exc, KeyboardInterrupt | SystemExit):
                raise
            raise TransportError(f"Zenoh could not start its runtimes: {exc}. ZENOH_RUNTIME is {layout!r}; it must "
                                 f"be a RON map such as {ZENOH_RUNTIME!r} (or unset, for that default)") from None
        else:
            if tc.mode == "router":
                _ROUTER_ZIDS.add(str(session.info.zid()))
            elif tc.mode == "client":
                _CONNECT[str(session.info.zid())] = tuple(tc.connect)
            if tc.credentials is not None:
                _USER[str(session.info.zid())] = tc.credentials.user
            return session
        who = f" as user {tc.credentials.user!r} (check the credentials)" if tc.credentials is not None else ""
        reachable = router_reachable(tc.connect) if tc.mode == "client" else True
        waited = clock() - t0
        refused = refused + 1 if reachable else 0
        # a router that accepts connections but refused this session twice in a row refuses it: once
        # may be a router still starting (its port open, its session layer not yet), seen under load
        if (reachable and (refused > 1 or waited >= tc.connect_wait_s)) or tc.connect_wait_s <= 0:
            raise TransportError(f"cannot open a Zenoh {tc.mode} session on {where}{who}: {error}") from None
        if waited >= tc.connect_wait_s:
            raise TransportError(f"no router reachable at {where} after {waited:.0f} s ({attempt} attempts, "
                                 f"--connect-wait {tc.connect_wait_s:g}): {error}") from None
        wait = min(5.0, 0.5 * 2.0 ** min(attempt - 1, 8), tc.connect_wait_s - waited)
        if reachable:
            wait = min(0.5, wait)
            log.warning("the router at %s is there but did not open a session (attempt %d: %s); once more in "
                        "%.1f s, in case it is still starting", where, attempt, error, wait)
        else:
            log.warning("no router reachable at %s yet (attempt %d); retrying in %.1f s, for up to %.0f s more",
                        where, attempt, wait, tc.connect_wait_s - waited)
        sleep(wait)
