"""A router restart is survived: the system runs under `aba up`'s launcher attached to an external
router (`aba hub`, a separate process), the router is SIGKILLed in the middle of an episode and
started again on the same port. Every session reconnects by itself and declares its keys and
liveliness tokens again: no service exits or is restarted, the episode that the outage hit ends
with a clear reason within a bounded time (or completes), and the next episodes run to their end
with every control step executed exactly once. Real processes, real Zenoh on 127.0.0.1; every
process is ended by its pid, every wait is bounded."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator

import pytest

from aba.loop.rollout import run_episode
from aba_lab.chaos.audit import StepAudit
from aba_proto import SERVICES, Keys, Observation
from aba_runtime.retry import RetryPolicy
from aba_runtime.supervision import RestartPolicy
from aba_runtime.transport import client_config, free_port, open_session, tcp_endpoint

from ..conftest import ROOT, shipped_launcher
from ..support import until, wait_alive

TASK, CONDITION = "sweep-trash", "paper"
RETRY = RetryPolicy(retry_deadline_s=90.0)


class _Router:
    """`aba hub` on a fixed port, started and SIGKILLed by this test (by its pid)."""

    def __init__(self, port: int) -> None:
        self.port, self.proc = port, None

    def start(self) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "aba", "hub", "--port", str(self.port)],
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
        line = self.proc.stdout.readline()  # "hub listening on …", or the error it exits with
        assert "listening" in line, line + self.proc.stdout.read()

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)


@pytest.fixture
def router() -> Iterator[_Router]:
    r = _Router(free_port())
    r.start()
    yield r
    r.kill()


def test_a_router_restart_is_survived_by_reconnecting(router: _Router) -> None:
    ep = tcp_endpoint("127.0.0.1", router.port)
    launcher = shipped_launcher(router=ep, restart=RestartPolicy(mode="on-failure"))
    with launcher:
        launcher.wait_ready(180)
        pids = {iid: p.pid for iid, p in launcher.procs.items()}
        session = open_session(client_config(ep))
        killed = threading.Event()

        def on_obs(obs: Observation) -> None:  # SIGKILL the router mid-episode (seed 1001, step 12)
            if obs.episode_id.startswith(f"{TASK}-{CONDITION}-1001-") and obs.step >= 12 and not killed.is_set():
                killed.set()
                router.kill()

        audit = StepAudit(session, launcher.keys, on_obs=on_obs)
        try:
            first = run_episode(session, launcher.keys, TASK, CONDITION, 1000, retry=RETRY, timeout=60)
            assert first.steps > 0 and not first.reason.startswith("error"), first.reason

            # the outage: the router dies mid-episode and comes back 2 s later on the same port
            done: dict = {}
            t = threading.Thread(target=lambda: done.update(rec=run_episode(
                session, launcher.keys, TASK, CONDITION, 1001, retry=RETRY, timeout=60)), daemon=True)
            t0 = time.monotonic()
            t.start()
            until("the router killed mid-episode", killed.is_set, 120)
            t_kill = time.monotonic()
            time.sleep(2.0)
            router.start()
            t.join(150)
            assert not t.is_alive(), "the episode the outage hit did not end"
            hit = done["rec"]
            print(f"the episode the outage hit: {hit.reason!r}, {hit.steps} steps, {time.monotonic() - t0:.1f} s")
            # the controller's own link went, and it says so (or the episode ran to its end first)
            assert hit.reason and (not hit.reason.startswith("error") or "lost its link to the router" in hit.reason), \
                hit.reason
            assert time.monotonic() - t_kill < 150  # ended within the bound of the outage, not of the wait for it

            # every service is back by its own reconnection: same processes, none restarted
            until("every token back", lambda: {(s.service, s.instance_id) for s in launcher.specs} <= launcher.alive, 60)
            assert {iid: p.pid for iid, p in launcher.procs.items()} == pids
            assert all(p.poll() is None for p in launcher.procs.values())
            assert set(launcher.restart_counts().values()) == {0} and launcher.failure is None
            assert {s.service for s in launcher.statuses()} == set(SERVICES)

            # the next episodes run to their end, every control step once
            for seed in (1002, 1003):
                rec = run_episode(session, launcher.keys, TASK, CONDITION, seed, retry=RETRY, timeout=60)
                assert not rec.reason.startswith("error"), rec.reason
                (eid,) = audit.episodes(f"{TASK}-{CONDITION}-{seed}-")
                assert audit.check(eid, rec.steps).clean
        finally:
            audit.close()
            session.close()


def test_a_service_started_before_its_router_waits_for_it_and_joins() -> None:
    """Router down at start: the service does not exit; it says it is waiting, tries again with
    back-off, and is live once the router comes up."""
    port = free_port()
    ep, keys = tcp_endpoint("127.0.0.1", port), Keys(f"t{uuid.uuid4().hex[:10]}")
    proc = subprocess.Popen([sys.executable, "-u", "-m", "services.expert", "--connect", ep, "--namespace",
                             keys.namespace, "--id", "expert-early", "--connect-wait", "90"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)
    reader.start()
    router, session = _Router(port), None
    try:
        until("the service says it waits for the router", lambda: any("no router reachable" in ln for ln in lines), 60)
        time.sleep(1.5)  # a retry or two more
        assert proc.poll() is None, "".join(lines)
        router.start()
        session = open_session(client_config(ep))
        wait_alive(session, keys, "expert", 60)
        assert sum("no router reachable" in ln for ln in lines) >= 2, "".join(lines)
        assert proc.poll() is None
    finally:
        if session is not None:
            session.close()
        if proc.poll() is None:
            proc.terminate()
            proc.wait(20)
        router.kill()
