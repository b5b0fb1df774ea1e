"""Supervision under the launcher and `aba up`: a killed service is restarted while the rest keep
serving, `--restart never` stops the system, a crash loop ends with a clear error, and the hub's own
death still leaves no process behind. Real processes, real Zenoh on 127.0.0.1; every process is
ended by its pid, every wait is bounded."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
import zenoh

from aba_proto import SERVICES, Keys, MatchReply, MatchRequest, ServiceStatus, decode
from aba_runtime.clients import PolicyClient, query
from aba_runtime.launcher import Launcher, LaunchError
from aba_runtime.pool import MatcherPool
from aba_runtime.supervision import ProcessSpec, RestartPolicy, default_specs
from aba_runtime.transport import client_config, free_port, open_session

from ..conftest import CKPT, CPUS, ROOT, shipped_args
from ..support import process_gone, until

TASK = "sweep-trash"
ABA = [sys.executable, "-m", "aba"]


def _statuses(session: zenoh.Session, keys: Keys) -> dict[str, ServiceStatus]:
    replies = session.get(keys.status_all, target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
                          timeout=5.0)
    out = [decode(r.ok.payload.to_bytes(), ServiceStatus) for r in replies if r.ok is not None]
    return {s.instance_id: s for s in out}


def _match_request() -> MatchRequest:
    img, seg = np.zeros((96, 96, 3), np.uint8), np.zeros((96, 96), np.uint8)
    return MatchRequest(f"r-{uuid.uuid4().hex[:6]}", "e", 0, TASK, "match doritos with m&ms",
                        proprio=np.zeros(10, np.float32), images={"front": img, "wrist": img},
                        segmentation={"front": seg, "wrist": seg})


def _launcher(specs: list[ProcessSpec], policy: RestartPolicy) -> Launcher:
    return Launcher(namespace=f"t{uuid.uuid4().hex[:10]}", port=free_port(), specs=specs, cpus=CPUS, restart=policy)


def test_killed_matcher_and_policy_are_restarted_while_the_rest_keep_serving() -> None:
    with _launcher(default_specs(2, shipped_args((TASK,))), RestartPolicy()) as launcher:
        launcher.wait_ready(120)
        session = open_session(client_config(launcher.endpoint))
        keys = Keys(launcher.namespace)
        pool = MatcherPool(session, keys)
        try:
            pool.wait_for(2, timeout=30)
            before = _statuses(session, keys)
            assert set(before) == {f"{n}-0" for n in SERVICES} | {"matcher-1"}
            old = launcher.procs["matcher-0"]

            launcher.kill("matcher-0")  # SIGKILL
            assert old.wait(10) == -signal.SIGKILL
            # the other worker serves while matcher-0 is down; the pool sends the request there
            until("matcher-0's token gone", lambda: "matcher-0" not in pool.workers(), 15)
            reply = pool.match(_match_request())
            assert len(reply.traj_ids) > 0 and pool.served.get("matcher-1", 0) >= 1
            assert launcher.failure is None
            # it comes back under the same instance id, as a new process, and answers again
            until("matcher-0 back", lambda: "matcher-0" in pool.workers(), 60)
            new = launcher.procs["matcher-0"]
            assert new.pid != old.pid and new.poll() is None
            reply = query(session, keys.matcher_match("matcher-0"), _match_request(), MatchReply, timeout=30)
            assert len(reply.traj_ids) > 0
            assert launcher.restart_counts()["matcher-0"] == 1
            assert any("matcher-0 exited (killed by SIGKILL)" in e for e in launcher.events)
            assert any(e.startswith("matcher-0 is back") for e in launcher.events)

            # the policy: killed, restarted, serves again
            old_policy = launcher.procs["policy-0"]
            launcher.kill("policy-0")
            assert old_policy.wait(10) == -signal.SIGKILL
            until("policy-0 back", lambda: ("policy", "policy-0") in launcher.alive
                   and launcher.procs["policy-0"].pid != old_policy.pid, 120)
            policy = PolicyClient(session, keys, TASK, timeout=60)
            z = policy.encode({"front": np.zeros((2, 96, 96, 3), np.uint8), "wrist": np.zeros((2, 96, 96, 3), np.uint8)},
                              np.zeros((2, 10), np.float32))
            assert z.shape[0] == 2 and np.isfinite(z).all()

            after = _statuses(session, keys)
            assert set(after) == set(before)  # nothing else went down
            for iid in set(before) - {"matcher-0", "policy-0"}:
                assert after[iid].pid == before[iid].pid, iid
            assert after["matcher-0"].pid == new.pid and after["policy-0"].pid == launcher.procs["policy-0"].pid
            assert launcher.restart_counts() == {**{i: 0 for i in before}, "matcher-0": 1, "policy-0": 1}
            assert launcher.failure is None
        finally:
            pool.close()
            session.close()


def test_a_crash_loop_ends_with_a_clear_error_after_the_bounded_restarts(tmp_path: Path) -> None:
    """The expert comes up with its file; the file goes; killed, its restarts exit at once."""
    f = tmp_path / "expert.toml"
    f.write_text('[objects.doritos]\ntask = "sweep-trash"\ncorresponds_to = "m&ms"\nsay = ["match doritos with m&ms"]\n')
    policy = RestartPolicy(backoff_s=0.2, max_backoff_s=0.4, max_restarts=2, window_s=120)
    with _launcher([ProcessSpec("expert", "expert-0", ("--expert-file", str(f)))], policy) as launcher:
        launcher.wait_ready(60)
        f.unlink()
        launcher.kill("expert-0")
        failure = launcher.wait_failure(90)
        assert failure is not None, list(launcher.events)
        assert failure.startswith("expert-0 exited (exit code 1)")
        assert "crash loop: 2 restarts within 120 s (--max-restarts 2); giving up" in failure
        assert "cannot read" in failure  # the service's own last words
        assert launcher.restart_counts() == {"expert-0": 2}
        waits = [e.split("restarting in ")[1] for e in launcher.events if "restarting in" in e]
        assert waits == ["0.2 s", "0.4 s"]  # the back-off doubled
        assert launcher.procs["expert-0"].poll() == 1  # given up: not started again
        time.sleep(1.0)
        assert launcher.restart_counts() == {"expert-0": 2}


def test_a_crash_looping_matcher_worker_is_given_up_and_the_pool_goes_on(tmp_path: Path) -> None:
    """Two workers come up with a catalogue file; the file goes; matcher-1, killed, fails on every
    restart: the launcher gives up on it, and the system goes on with matcher-0."""
    catalog = tmp_path / "extra.toml"
    catalog.write_text("")  # a valid, empty user catalogue
    extra = {"matcher": ["--checkpoints", str(CKPT), "--preload", TASK, "--catalog", str(catalog)]}
    specs = [s for s in default_specs(2, extra) if s.service == "matcher"]
    policy = RestartPolicy(backoff_s=0.2, max_backoff_s=0.4, max_restarts=2, window_s=120)
    with _launcher(specs, policy) as launcher:
        launcher.wait_ready(120)
        catalog.unlink()
        launcher.kill("matcher-1")
        until("the launcher gave up on matcher-1",
              lambda: any("the matcher pool goes on with matcher-0" in e for e in launcher.events), 120)
        assert any("matcher-1 exited" in e and "crash loop" in e for e in launcher.events), list(launcher.events)
        assert launcher.failure is None
        session = open_session(client_config(launcher.endpoint))
        try:
            reply = query(session, launcher.keys.matcher_match("matcher-0"), _match_request(), MatchReply, timeout=60)
            assert len(reply.traj_ids) > 0
        finally:
            session.close()
        assert launcher.procs["matcher-0"].poll() is None and launcher.restart_counts()["matcher-0"] == 0


def test_a_service_that_fails_at_start_is_not_restarted() -> None:
    with _launcher([ProcessSpec("expert", "expert-0", ("--bogus-flag",))], RestartPolicy(mode="always")) as launcher:
        with pytest.raises(LaunchError, match="expert-0 exited with code 2 before it came up"):
            launcher.wait_ready(60)
        assert launcher.restart_counts() == {"expert-0": 0}


class _Up:
    """An `aba up` process this test started, its output read by a thread into :attr:`lines`."""

    def __init__(self, port: int, ns: str, *extra: str) -> None:
        self.proc = subprocess.Popen([*ABA, "up", "--port", str(port), "--namespace", ns, "--quiet", "--matchers", "2",
                                      *extra], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT,
                                     start_new_session=True)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line)

    @property
    def output(self) -> str:
        return "".join(self.lines)

    def wait_for(self, needle: str, timeout: float) -> None:
        until(f"{needle!r} in the output of aba up:\n{self.output[-3000:]}",
               lambda: needle in self.output or self.proc.poll() is not None, timeout)
        assert needle in self.output, self.output[-3000:]

    def end(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()  # only the `aba up` this test started, by its pid
            self.proc.wait(10)
        self._reader.join(5)


def _pids(port: int, ns: str) -> dict[str, int]:
    session = open_session(client_config(f"tcp/127.0.0.1:{port}"))
    try:
        return {i: s.pid for i, s in _statuses(session, Keys(ns)).items()}
    finally:
        session.close()


def test_aba_up_restarts_a_killed_matcher_and_its_own_death_leaves_no_process() -> None:
    port, ns = free_port(), f"t{uuid.uuid4().hex[:8]}"
    up = _Up(port, ns)
    try:
        up.wait_for("all services up (--restart on-failure)", 120)
        pids = _pids(port, ns)
        assert len(pids) == len(SERVICES) + 1
        os.kill(pids["matcher-0"], signal.SIGKILL)  # a worker this test's `aba up` started
        up.wait_for("matcher-0 is back", 60)
        out = up.output
        assert "matcher-0 exited (killed by SIGKILL)" in out and "restarting in 0.5 s" in out
        now = _pids(port, ns)
        assert set(now) == set(pids) and now["matcher-0"] != pids["matcher-0"]
        assert all(now[i] == pids[i] for i in pids if i != "matcher-0")  # the rest kept running
        assert up.proc.poll() is None
        # the hub's own death: every service ends (parent-death signal), the restarted one too
        os.kill(up.proc.pid, signal.SIGKILL)
        up.proc.wait(10)
        everything = set(pids.values()) | set(now.values())
        until("every service gone", lambda: all(process_gone(p) for p in everything), 20)
    finally:
        up.end()


def test_aba_up_restart_never_stops_the_system_when_a_service_dies() -> None:
    port, ns = free_port(), f"t{uuid.uuid4().hex[:8]}"
    up = _Up(port, ns, "--restart", "never")
    try:
        up.wait_for("all services up (--restart never)", 120)
        pids = _pids(port, ns)
        os.kill(pids["matcher-1"], signal.SIGKILL)  # a worker this test's `aba up` started
        assert up.proc.wait(60) == 1, up.output[-3000:]
        up.end()
        out = up.output
        assert "matcher-1 exited (killed by SIGKILL)" in out and "not restarted (--restart never)" in out
        assert "stopped all services" in out
        until("every service gone", lambda: all(process_gone(p) for p in pids.values()), 20)
    finally:
        up.end()
