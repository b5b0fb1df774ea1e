"""``aba up``: start the hub and every service as separate processes on loopback, and keep them up.

The launcher process itself holds the embedded hub (a Zenoh session in router mode on
``tcp/127.0.0.1:<port>``), or attaches as a client to an external router (``--router``). It spawns each
service with ``python -m services.<name> --connect <hub> --namespace <ns> --id <id>``, streams their
output with a service prefix, and waits until every instance has declared its liveliness token
``aba/<ns>/alive/<service>/<id>``. On stop it sends SIGTERM to the processes it started (by pid), waits,
then SIGKILLs stragglers. Children also get ``PR_SET_PDEATHSIG`` so a killed launcher leaves no orphans.

Supervision: a thread watches the started processes. When one exits, the launcher says why (exit
code or signal) and, as its :class:`RestartPolicy` says, starts it again under the same instance
id after a back-off (doubling per quick failure, reset once it stays up), and says when its
liveliness token is back; the others keep running. A process that exits before it ever came up
is not restarted (a bad flag or file does not get better by retrying), nor one whose restarts
exceed the policy's budget (a crash loop): then :attr:`Launcher.failure` says why, and the owner
(``aba up``) stops the system — unless it is one worker of a pool (:data:`POOLED`, the matcher)
whose other workers are still supervised: then the launcher gives up on that worker and the pool
goes on. The specs and the restart rules are plain data in ``aba_runtime.supervision``.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import zenoh

from aba_proto import Keys, ServiceStatus, decode
from aba_proto.codec import ProtocolError
from aba_runtime.lifetime import load_prctl, set_pdeathsig
from aba_runtime.supervision import (
    POOLED,
    Child,
    NoRestart,
    ProcessSpec,
    RestartHistory,
    RestartPolicy,
    default_specs,
    describe_exit,
)
from aba_runtime.transport import (
    CREDENTIALS_ENV,
    DEFAULT_CONNECT_WAIT_S,
    LOOPBACK,
    ROLES,
    TLS_CA_ENV,
    check_tls_ca,
    client_config,
    hub_config,
    load_credentials,
    open_session,
    tcp_endpoint,
)

log = logging.getLogger(__name__)


class LaunchError(RuntimeError):
    """A service did not come up (names it) or the hub could not start."""


@dataclass
class Launcher:
    """Runs the system; use as a context manager or call start()/stop().

    ``restart``: the supervision policy; the default here keeps a dead process dead (tests and
    experiment harnesses see deaths as they happen), ``aba up`` passes ``on-failure``.
    ``on_event``: called with each supervision message (a death, a restart, a come-back; not
    the final :attr:`failure`, which the owner reports); without it they go to the log."""

    namespace: str = "sim0"
    port: int = 7447
    specs: list[ProcessSpec] = field(default_factory=default_specs)
    router: str | None = None
    sink: Callable[[str, str], None] | None = None
    env: dict[str, str] = field(default_factory=dict)  # for every process
    service_env: dict[str, dict[str, str]] = field(default_factory=dict)  # for one service's only (secrets)
    cpus: str | None = None
    restart: RestartPolicy = field(default_factory=lambda: RestartPolicy(mode="never"))
    on_event: Callable[[str], None] | None = None
    poll_s: float = 0.1
    credentials: Path | None = None  # a folder of user:password files named by role (robot, brain, expert)
    tls_ca: str | None = None  # the CA certificate every process verifies a tls/ router with

    def __post_init__(self) -> None:
        self.keys = Keys(self.namespace)
        self.procs: dict[str, subprocess.Popen[str]] = {}  # the current process of each instance
        self.alive: set[tuple[str, str]] = set()
        self.failure: str | None = None  # why the system cannot go on (a service that stays down)
        self.events: collections.deque[str] = collections.deque(maxlen=200)
        self._children: dict[str, Child] = {}
        self._lock = threading.RLock()
        self._alive_changed = threading.Condition(self._lock)
        self._stopping = threading.Event()
        self._supervisor: threading.Thread | None = None
        self._tails: dict[str, collections.deque[str]] = {}
        self._tail_lock = threading.Lock()
        self.session: zenoh.Session | None = None
        self._liveliness_sub = None

    @property
    def endpoint(self) -> str:
        return self.router or tcp_endpoint(LOOPBACK, self.port)

    # ------------------------------------------------------------------ start
    def role_credentials(self, role: str) -> Path:
        """The credentials file of ``role`` in :attr:`credentials` (checked: LaunchError names a bad one)."""
        assert self.credentials is not None
        path = self.credentials / role
        try:
            load_credentials(path)
        except ValueError as exc:
            raise LaunchError(f"{exc} (--credentials {self.credentials} needs one file per role: "
                              f"{', '.join(sorted(set(ROLES.values())))})") from None
        return path

    def start(self) -> None:
        if self.credentials is not None and not self.router:
            raise LaunchError("--credentials is for an external router (--router); the embedded hub has no "
                              "access control")
        creds = load_credentials(self.role_credentials("brain")) if self.credentials is not None else None
        if self.credentials is not None:
            for role in set(ROLES.values()):
                self.role_credentials(role)
        if self.tls_ca is not None:
            try:
                check_tls_ca(self.tls_ca)
            except ValueError as exc:
                raise LaunchError(str(exc)) from None
        tc = (replace(client_config(self.router, credentials=creds, tls_ca=self.tls_ca), connect_wait_s=DEFAULT_CONNECT_WAIT_S)
              if self.router else hub_config(self.port))
        self.session = open_session(tc)  # TransportError names a port in use
        self._liveliness_sub = self.session.liveliness().declare_subscriber(
            self.keys.alive_all, self._on_liveliness, history=True)
        load_prctl()
        with self._lock:
            for spec in self.specs:
                self._spawn(spec)
        # PR_SET_PDEATHSIG fires when the *thread* that forked a child ends: the supervisor, which
        # starts the restarted processes, lives until stop()
        self._supervisor = threading.Thread(target=self._supervise, name="aba-supervisor", daemon=True)
        self._supervisor.start()

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        parsed = self.keys.parse_alive(str(sample.key_expr))
        if parsed is None:
            return
        with self._alive_changed:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(parsed)
                child = self._children.get(parsed[1])
                if child is not None and child.spec.service == parsed[0]:
                    child.seen_up = True
                    if child.down_since is not None and child.restart_at is None and not child.done:
                        self._event(f"{parsed[1]} is back (pid {child.proc.pid}) after "
                                    f"{time.monotonic() - child.down_since:.1f} s down; "
                                    f"restarts so far: {child.history.count}")
                        child.down_since = None
            else:
                self.alive.discard(parsed)
                child = self._children.get(parsed[1])
                if child is not None:  # a dying process's socket closes before it can be reaped: look again in 1 s
                    timer = threading.Timer(1.0, self._token_lost, (parsed, child.proc))
                    timer.daemon = True
                    timer.start()
            self._alive_changed.notify_all()

    def _spawn(self, spec: ProcessSpec) -> None:
        """Start (or restart) one instance; the caller holds the lock."""
        argv = [spec.python or sys.executable, "-u", "-m", f"services.{spec.service}", "--connect", self.endpoint,
                "--namespace", self.namespace, "--id", spec.instance_id, *spec.extra_args]
        if self.cpus:
            argv = ["taskset", "-c", self.cpus, *argv]
        # OpenMP threads wait passively: busy-waiting torch threads starve the other services on 2 cores
        env = {"OMP_WAIT_POLICY": "PASSIVE", **os.environ, "PYTHONUNBUFFERED": "1", **self.env,
               **self.service_env.get(spec.service, {})}
        if self.credentials is not None:  # each service authenticates as its role
            env[CREDENTIALS_ENV] = str(self.credentials / ROLES[spec.service])
        if self.tls_ca is not None:
            env[TLS_CA_ENV] = str(self.tls_ca)
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                text=True, env=env, start_new_session=True, preexec_fn=set_pdeathsig)
        self.procs[spec.instance_id] = proc
        tail = self._tails.setdefault(spec.instance_id, collections.deque(maxlen=20))
        pump = threading.Thread(target=self._pump, args=(spec.instance_id, proc, tail), daemon=True)
        pump.start()
        child = self._children.get(spec.instance_id)
        if child is None:
            self._children[spec.instance_id] = Child(spec, proc, pump, RestartHistory(self.restart))
        else:
            child.proc, child.pump, child.started_at, child.restart_at = proc, pump, time.monotonic(), None

    def _pump(self, name: str, proc: subprocess.Popen[str], tail: collections.deque[str]) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            line = line.rstrip("\n")
            with self._tail_lock:
                tail.append(line)
            if self.sink is not None:
                self.sink(name, line)

    # ------------------------------------------------------------------ supervision
    def _token_lost(self, key: tuple[str, str], proc: subprocess.Popen[str]) -> None:
        """Its token ended 1 s ago: say so if the process still runs (a lease, 10 s, of silence, or its link)."""
        with self._lock:
            if proc.poll() is None and key not in self.alive and not self._stopping.is_set():
                self._event(f"{key[1]}'s liveliness token ended while its process (pid {proc.pid}) is still "
                            "running: its session lost the router (a lease of silence, or the link)")

    def _event(self, message: str) -> None:
        self.events.append(message)
        if self.on_event is not None:
            self.on_event(message)
        else:
            log.warning("%s", message)

    def _supervise(self) -> None:
        while not self._stopping.wait(self.poll_s):
            try:
                self._supervise_once(time.monotonic())
            except Exception:  # the supervisor must outlive any one bad step
                log.exception("supervision step failed")

    def _supervise_once(self, now: float) -> None:
        for child in list(self._children.values()):
            if child.done:
                continue
            if child.restart_at is not None:
                if now >= child.restart_at:
                    with self._lock:
                        if self._stopping.is_set():
                            return
                        try:
                            self._spawn(child.spec)
                        except OSError as exc:
                            child.done = True
                            self._fail(f"{child.spec.instance_id} could not be restarted: {exc}")
                            continue
                    self._event(f"{child.spec.instance_id} restarted (pid {child.proc.pid}, "
                                f"restart {child.history.count})")
                continue
            rc = child.proc.poll()
            if rc is not None:
                self._on_exit(child, rc, now)

    def _on_exit(self, child: Child, rc: int, now: float) -> None:
        iid, uptime = child.spec.instance_id, now - child.started_at
        child.pump.join(timeout=1.0)  # its last lines, for the message
        with self._tail_lock:
            tail = "\n  ".join(list(self._tails[iid])[-8:])
        with self._lock:
            if self._stopping.is_set():
                return
            child.down_since = child.down_since or now
            if not child.seen_up:
                child.done = True
                what = f"exited with code {rc}" if rc >= 0 else describe_exit(rc)
                self._fail(f"{iid} {what} before it came up:\n  {tail}")
                return
            try:
                delay = child.history.on_exit(rc, uptime, now)
            except NoRestart as exc:
                child.done = True
                why = f"{iid} exited ({describe_exit(rc)}) after {uptime:.1f} s; {exc}:\n  {tail}"
                # a crash-looping worker of a pool: the others serve on, the system goes on (a death the
                # policy does not restart at all, --restart never, stops the system as asked)
                others = self._pool_left(child) if child.history.policy.restarts(rc) else []
                if others:
                    self._event(f"{why}\n  the {child.spec.service} pool goes on with {', '.join(others)}")
                    return
                self._fail(why)
                return
            child.restart_at = now + delay
        self._event(f"{iid} exited ({describe_exit(rc)}) after {uptime:.1f} s up; restarting in {delay:.1f} s")

    def _pool_left(self, child: Child) -> list[str]:
        """The other instances of ``child``'s service still supervised, when that service is a
        pool (the matcher workers): one given up on does not stop the system while they serve."""
        if child.spec.service not in POOLED:
            return []
        return sorted(c.spec.instance_id for c in self._children.values()
                      if c is not child and c.spec.service == child.spec.service and not c.done)

    def _fail(self, message: str) -> None:
        """A service stays down: :attr:`failure` says why (the owner reports it; without an
        ``on_event`` it is logged here too)."""
        with self._alive_changed:
            if self.failure is None:
                self.failure = message
            self._alive_changed.notify_all()
        self.events.append(message)
        if self.on_event is None:
            log.warning("%s", message)

    def restart_counts(self) -> dict[str, int]:
        """How often each instance has been restarted."""
        with self._lock:
            return {iid: c.history.count for iid, c in self._children.items()}

    def wait_failure(self, timeout: float) -> str | None:
        """Block up to ``timeout`` seconds for a service that will not come back; its reason, or None."""
        deadline = time.monotonic() + timeout
        with self._alive_changed:
            while self.failure is None and (left := deadline - time.monotonic()) > 0:
                self._alive_changed.wait(left)
            return self.failure

    # ------------------------------------------------------------------ readiness
    def wait_ready(self, timeout: float = 30.0) -> None:
        """Block until every started instance is alive; LaunchError names any that is not."""
        expected = {(s.service, s.instance_id) for s in self.specs}
        deadline = time.monotonic() + timeout
        with self._alive_changed:
            while not expected <= self.alive:
                if self.failure is not None:
                    raise LaunchError(self.failure)
                left = deadline - time.monotonic()
                if left <= 0:
                    missing = sorted(i for _, i in expected - self.alive)
                    raise LaunchError(f"not up after {timeout:.0f} s: {', '.join(missing)} (no liveliness token seen)")
                self._alive_changed.wait(min(left, 0.2))

    def statuses(self, timeout: float = 5.0) -> list[ServiceStatus]:
        """Ask every instance in the namespace for its status (query target ALL, no consolidation)."""
        assert self.session is not None
        replies = self.session.get(self.keys.status_all, target=zenoh.QueryTarget.ALL,
                                   consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout)
        out = []
        for r in replies:
            if r.ok is None:
                continue
            try:
                out.append(decode(r.ok.payload.to_bytes(), ServiceStatus))
            except ProtocolError as exc:
                log.warning("bad status reply on %s: %s", r.ok.key_expr, exc)
        return sorted(out, key=lambda s: (s.service, s.instance_id))

    # ------------------------------------------------------------------ stop
    def kill(self, instance_id: str, sig: int = signal.SIGKILL) -> None:
        """Send ``sig`` to one started process (tests use it to kill a worker)."""
        with self._lock:
            proc = self.procs[instance_id]
            if proc.poll() is None:
                os.kill(proc.pid, sig)

    def stop(self, grace: float = 10.0) -> None:
        """End supervision, SIGTERM every process we started, SIGKILL what is left after ``grace`` seconds."""
        self._stopping.set()
        if self._supervisor is not None:
            self._supervisor.join(timeout=5)
        with self._lock:
            procs = dict(self.procs)
            pumps = [c.pump for c in self._children.values()]
        for proc in procs.values():
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + grace
        for name, proc in procs.items():
            try:
                proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop within %.0f s; killing pid %d", name, grace, proc.pid)
                proc.kill()
                proc.wait(5)
        for t in pumps:
            t.join(timeout=2)
        if self._liveliness_sub is not None:
            self._liveliness_sub.undeclare()
            self._liveliness_sub = None
        if self.session is not None:
            self.session.close()
            self.session = None

    def __enter__(self) -> Launcher:
        try:
            self.start()
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
