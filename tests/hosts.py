"""Several hosts on one machine, for tests: Linux network namespaces joined to a router namespace
by veth links that lead nowhere else.

``Hosts(["robot", "m1", "m2"])`` makes namespace ``<prefix>-router`` and one per host; host i
gets the link ``10.213.i.2/30`` ↔ router ``10.213.i.1/30``. Nothing else: no default route, no
link to the machine's own namespace. :meth:`Hosts.check` verifies that before anything starts
(every namespace's routes are its own /30s, every link is the veth this harness made or ``lo``),
and the context manager removes everything it made — the processes it started (by pid), then
the namespaces, whose veths go with them — also on failure. :meth:`cut` / :meth:`heal` take a
host's link down and up (a partition). Needs root and ``ip`` (iproute2): :func:`unavailable`
says why not, for a skip.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import uuid
from collections.abc import Sequence
from pathlib import Path


def unavailable() -> str | None:
    """Why namespaces cannot be made here (None: they can)."""
    if os.geteuid() != 0:
        return "network namespaces need root"
    if shutil.which("ip") is None:
        return "no `ip` (iproute2)"
    probe = f"abaprobe{uuid.uuid4().hex[:6]}"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if made.returncode != 0:
        return f"`ip netns add` failed: {made.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


def _ip(*args: str) -> str:
    out = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20)
    if out.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {out.stderr.strip()}")
    return out.stdout


class Hosts:
    """The namespaces, their links and the processes started in them (see the module docstring)."""

    def __init__(self, hosts: Sequence[str], log_dir: Path) -> None:
        tag = uuid.uuid4().hex[:6]
        self.router = f"aba{tag}-router"
        self.ns = {h: f"aba{tag}-{h}" for h in hosts}
        self.index = {h: i + 1 for i, h in enumerate(hosts)}
        self.log_dir = log_dir
        self.procs: list[subprocess.Popen] = []
        self._made: list[str] = []

    def router_ip(self, host: str) -> str:
        """The router's address on ``host``'s link."""
        return f"10.213.{self.index[host]}.1"

    def host_ip(self, host: str) -> str:
        return f"10.213.{self.index[host]}.2"

    def _veth(self, host: str) -> tuple[str, str]:
        """(router end, host end) names of ``host``'s link (≤ 15 characters)."""
        return f"vr{self.index[host]}{self.router[3:9]}", f"vh{self.index[host]}{self.router[3:9]}"

    def __enter__(self) -> Hosts:
        try:
            for ns in (self.router, *self.ns.values()):
                _ip("netns", "add", ns)
                self._made.append(ns)
                _ip("-n", ns, "link", "set", "lo", "up")
            for host, ns in self.ns.items():
                r_end, h_end = self._veth(host)
                # both ends are created inside namespaces this harness owns: never in the machine's own
                _ip("-n", self.router, "link", "add", r_end, "type", "veth", "peer", "name", h_end, "netns", ns)
                _ip("-n", self.router, "addr", "add", f"{self.router_ip(host)}/30", "dev", r_end)
                _ip("-n", ns, "addr", "add", f"{self.host_ip(host)}/30", "dev", h_end)
                _ip("-n", self.router, "link", "set", r_end, "up")
                _ip("-n", ns, "link", "set", h_end, "up")
            self.check()
        except BaseException:
            self.close()
            raise
        return self

    def check(self) -> None:
        """Every namespace has only the links and routes made here: no default route, no way out."""
        for host, ns in self.ns.items():
            routes = _ip("-n", ns, "route", "show").strip().splitlines()
            assert routes == [f"10.213.{self.index[host]}.0/30 dev {self._veth(host)[1]} proto kernel scope link "
                              f"src {self.host_ip(host)}"], (ns, routes)
            links = {ln.split(":")[1].strip().split("@")[0] for ln in _ip("-n", ns, "-o", "link").splitlines()}
            assert links == {"lo", self._veth(host)[1]}, (ns, links)
        routes = _ip("-n", self.router, "route", "show").strip().splitlines()
        assert len(routes) == len(self.ns) and not any(r.startswith("default") for r in routes), routes
        assert all(r.startswith("10.213.") for r in routes), routes

    def run(self, host: str, argv: Sequence[str], name: str, env: dict[str, str] | None = None) -> subprocess.Popen:
        """Start ``argv`` in ``host``'s namespace ("router" for the router's), output to ``<log_dir>/<name>.log``."""
        ns = self.router if host == "router" else self.ns[host]
        log = (self.log_dir / f"{name}.log").open("w")
        proc = subprocess.Popen(["ip", "netns", "exec", ns, *argv], stdout=log, stderr=subprocess.STDOUT,
                                env={**os.environ, **(env or {})}, start_new_session=True)
        self.procs.append(proc)
        return proc

    def output(self, name: str) -> str:
        return (self.log_dir / f"{name}.log").read_text()

    def cut(self, host: str) -> None:
        """Partition ``host`` from the router: its link down on the router's side."""
        _ip("-n", self.router, "link", "set", self._veth(host)[0], "down")

    def heal(self, host: str) -> None:
        _ip("-n", self.router, "link", "set", self._veth(host)[0], "up")

    def close(self) -> None:
        for proc in self.procs:  # only the processes started here, by their pid (a session each)
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGTERM)
        for proc in self.procs:
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(5)
        for ns in reversed(self._made):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=20)
        self._made.clear()

    def __exit__(self, *exc: object) -> None:
        self.close()
