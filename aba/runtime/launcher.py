"""``aba up``: start the hub and every service as separate processes on loopback.

The launcher process itself holds the embedded hub (a Zenoh session in router mode on
``tcp/127.0.0.1:<port>``), or attaches as a client to an external router (``--router``). It
spawns each service with ``python -m services.<name> --connect <hub> --namespace <ns> --id <id>``,
streams their output with a service prefix, and waits until every instance has declared its
liveliness token ``aba/<ns>/alive/<service>/<id>``. On stop it sends SIGTERM to the processes it
started (by pid), waits, then SIGKILLs stragglers. Children also get ``PR_SET_PDEATHSIG`` so a
killed launcher leaves no orphans.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import zenoh

from aba_proto import SERVICES, Keys, ServiceStatus, decode
from aba_proto.codec import ProtocolError

from .transport import LOOPBACK, client_config, hub_config, open_session, tcp_endpoint

log = logging.getLogger(__name__)
_PR_SET_PDEATHSIG = 1


class LaunchError(RuntimeError):
    """A service did not come up (names it) or the hub could not start."""


@dataclass(frozen=True)
class ProcessSpec:
    """One process to start: service name, instance id, extra flags for its entry point."""

    service: str
    instance_id: str
    extra_args: tuple[str, ...] = ()


def default_specs(matchers: int = 1, extra: dict[str, Sequence[str]] | None = None) -> list[ProcessSpec]:
    """One instance of each service, ``matchers`` matcher workers."""
    if matchers < 1:
        raise ValueError("--matchers must be >= 1")
    extra = extra or {}
    specs = []
    for name in SERVICES:
        count = matchers if name == "matcher" else 1
        specs += [ProcessSpec(name, f"{name}-{i}", tuple(extra.get(name, ()))) for i in range(count)]
    return specs


def _set_pdeathsig() -> None:  # runs in the child between fork and exec
    with contextlib.suppress(OSError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


@dataclass
class Launcher:
    """Runs the system; use as a context manager or call start()/stop()."""

    namespace: str = "sim0"
    port: int = 7447
    specs: list[ProcessSpec] = field(default_factory=default_specs)
    router: str | None = None
    sink: Callable[[str, str], None] | None = None
    env: dict[str, str] = field(default_factory=dict)
    cpus: str | None = None

    def __post_init__(self) -> None:
        self.keys = Keys(self.namespace)
        self.procs: dict[str, subprocess.Popen[str]] = {}
        self.alive: set[tuple[str, str]] = set()
        self._alive_changed = threading.Condition()
        self._threads: list[threading.Thread] = []
        self._tails: dict[str, list[str]] = {}
        self.session: zenoh.Session | None = None
        self._liveliness_sub = None

    @property
    def endpoint(self) -> str:
        return self.router or tcp_endpoint(LOOPBACK, self.port)

    # ------------------------------------------------------------------ start
    def start(self) -> None:
        tc = client_config(self.router) if self.router else hub_config(self.port)
        self.session = open_session(tc)  # TransportError names a port in use
        self._liveliness_sub = self.session.liveliness().declare_subscriber(
            self.keys.alive_all, self._on_liveliness, history=True)
        for spec in self.specs:
            self._spawn(spec)

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        parsed = self.keys.parse_alive(str(sample.key_expr))
        if parsed is None:
            return
        with self._alive_changed:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(parsed)
            else:
                self.alive.discard(parsed)
            self._alive_changed.notify_all()

    def _spawn(self, spec: ProcessSpec) -> None:
        argv = [sys.executable, "-u", "-m", f"services.{spec.service}", "--connect", self.endpoint,
                "--namespace", self.namespace, "--id", spec.instance_id, *spec.extra_args]
        if self.cpus:
            argv = ["taskset", "-c", self.cpus, *argv]
        # OpenMP threads wait passively: busy-waiting torch threads starve the other services on 2 cores
        env = {"OMP_WAIT_POLICY": "PASSIVE", **os.environ, "PYTHONUNBUFFERED": "1", **self.env}
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                text=True, env=env, start_new_session=True, preexec_fn=_set_pdeathsig)
        self.procs[spec.instance_id] = proc
        self._tails[spec.instance_id] = []
        t = threading.Thread(target=self._pump, args=(spec.instance_id, proc), daemon=True)
        t.start()
        self._threads.append(t)

    def _pump(self, name: str, proc: subprocess.Popen[str]) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            line = line.rstrip("\n")
            tail = self._tails[name]
            tail.append(line)
            del tail[:-20]
            if self.sink is not None:
                self.sink(name, line)

    # ------------------------------------------------------------------ readiness
    def wait_ready(self, timeout: float = 30.0) -> None:
        """Block until every started instance is alive; LaunchError names any that is not."""
        expected = {(s.service, s.instance_id) for s in self.specs}
        deadline = time.monotonic() + timeout
        with self._alive_changed:
            while not expected <= self.alive:
                for spec in self.specs:
                    rc = self.procs[spec.instance_id].poll()
                    if rc is not None:
                        tail = "\n  ".join(self._tails[spec.instance_id][-8:])
                        raise LaunchError(f"{spec.instance_id} exited with code {rc} before it came up:\n  {tail}")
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
        proc = self.procs[instance_id]
        if proc.poll() is None:
            os.kill(proc.pid, sig)

    def stop(self, grace: float = 10.0) -> None:
        """SIGTERM every process we started, SIGKILL what is left after ``grace`` seconds."""
        for proc in self.procs.values():
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + grace
        for name, proc in self.procs.items():
            try:
                proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop within %.0f s; killing pid %d", name, grace, proc.pid)
                proc.kill()
                proc.wait(5)
        for t in self._threads:
            t.join(timeout=2)
        if self._liveliness_sub is not None:
            self._liveliness_sub.undeclare()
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
