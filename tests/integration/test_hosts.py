"""Across hosts for real: the router, the robot and two matcher hosts in network namespaces of
their own (``tests.hosts``), joined to the router's by veth links only (checked before anything
starts, removed after), with `zenohd` 1.10.2 and `deploy/zenohd.json5`'s TLS and access control.

- one ABA episode runs across them: the robot host's controller, sim, policy, detector and expert;
  retrieval on the matcher hosts;
- a partition: mid-run, the link of one matcher host goes down — the pool passes that worker
  over once a request there times out (its liveliness token can outlive the cut by a lease or
  more: the router notices the silence only then), the episodes finish on the other host, and the
  pool's accounting and the workers' served counts balance (no request lost or answered twice);
  the link comes back: the same worker process rejoins and serves again;
- the robot host cut from the router inside an episode: the controller reports the lost link
  within a bounded time and the episode's record says so.

Skips, saying why, where namespaces cannot be made or zenohd is not built. Only the processes
started here are ended, by their pid; every wait is bounded."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from aba.credentials import write_credentials, write_tls
from aba_runtime.transport import CREDENTIALS_ENV, TLS_CA_ENV
from aba_runtime.zenohd import deploy_overrides, zenohd_argv

from ..conftest import CKPT, ROOT
from ..hosts import Hosts, unavailable
from .test_zenohd import zenohd_binary

TASK, CONDITION = "object-in-cup", "pencil"
PORT = 7447  # each namespace has its own ports: nothing else listens there
_why = unavailable() or (None if zenohd_binary() else "zenohd 1.10.2 is not built here (`.ci/run` builds it)")
pytestmark = pytest.mark.skipif(_why is not None, reason=_why or "")


class Deployment:
    """The hosts, the secrets, the router and the services; helpers that run in the robot host."""

    def __init__(self, hosts: Hosts, secrets: Path, namespace: str) -> None:
        self.hosts, self.secrets, self.namespace = hosts, secrets, namespace

    def env(self, role: str) -> dict[str, str]:
        return {CREDENTIALS_ENV: str(self.secrets / role), TLS_CA_ENV: str(self.secrets / "ca.pem"),
                "PYTHONPATH": str(ROOT), "MUJOCO_GL": "egl", "OMP_WAIT_POLICY": "PASSIVE"}

    def endpoint(self, host: str) -> str:
        return f"tls/{self.hosts.router_ip(host)}:{PORT}"

    def service(self, host: str, service: str, instance: str, *extra: str) -> None:
        role = {"sim": "robot", "expert": "expert"}.get(service, "brain")
        self.hosts.run(host, [sys.executable, "-u", "-m", f"services.{service}", "--connect", self.endpoint(host),
                              "--namespace", self.namespace, "--id", instance, *extra], instance, self.env(role))

    def aba(self, *args: str, role: str = "brain", timeout: float = 300) -> subprocess.CompletedProcess:
        """``aba ARGS`` in the robot host, to its end (bounded)."""
        argv = ["ip", "netns", "exec", self.hosts.ns["robot"], sys.executable, "-m", "aba", *args]
        return subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=timeout,
                              env={**os.environ, **self.env(role)})

    def live(self) -> dict[str, dict]:
        """Instance → its monitor row, from `aba monitor --once --json` in the robot host."""
        out = self.aba("monitor", "--once", "--json", "--window", "1", "--connect", self.endpoint("robot"),
                       "--namespace", self.namespace, role="monitor", timeout=60)
        if out.returncode != 0:
            return {}
        return {s["instance"]: s for s in json.loads(out.stdout)["services"] if s["alive"]}

    def wait_live(self, instances: set[str], timeout: float, present: bool = True) -> dict[str, dict]:
        """Until every one of ``instances`` is live and has answered its status (its row has a pid:
        a token can be back before the status query gets through), or (``present=False``) none is
        live; the rows then."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            live = self.live()
            answered = {i for i, row in live.items() if row.get("pid") is not None}
            if (instances <= answered) if present else not (instances & set(live)):
                return live
            time.sleep(1.0)
        pytest.fail(f"not within {timeout:.0f} s: {sorted(instances)} {'live' if present else 'gone'} "
                    f"(live: {sorted(self.live())})")


@pytest.fixture(scope="module")
def deployment(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Deployment]:
    logs = tmp_path_factory.mktemp("hosts")
    with Hosts(["robot", "m1", "m2"], logs) as hosts:
        secrets = tmp_path_factory.mktemp("secrets")
        write_credentials(secrets)
        write_tls(secrets, [hosts.router_ip(h) for h in hosts.ns], days=1)
        listen = [f"tls/{hosts.router_ip(h)}:{PORT}" for h in hosts.ns]  # the router's end of each link
        hosts.run("router", zenohd_argv(zenohd_binary(), deploy_overrides(listen, secrets)), "zenohd")
        d = Deployment(hosts, secrets, f"t{uuid.uuid4().hex[:8]}")
        ck = ("--checkpoints", str(CKPT))
        d.service("robot", "sim", "sim-0")
        d.service("robot", "policy", "policy-0", *ck)
        d.service("robot", "detector", "detector-0", *ck)
        d.service("robot", "expert", "expert-0")
        for host in ("m1", "m2"):
            d.service(host, "matcher", f"matcher-{host}", *ck, "--preload", TASK)
        d.wait_live({"sim-0", "policy-0", "detector-0", "expert-0", "matcher-m1", "matcher-m2"}, 240)
        hosts.check()  # still nothing but the links made here
        yield d


def _rollout(d: Deployment, episodes: int, seed: int, retry_deadline: float = 90) -> subprocess.Popen:
    argv = ["ip", "netns", "exec", d.hosts.ns["robot"], sys.executable, "-m", "aba", "rollout", "--task", TASK,
            "--condition", CONDITION, "--method", "aba", "--episodes", str(episodes), "--seed", str(seed),
            "--connect", d.endpoint("robot"), "--namespace", d.namespace, "--json", "--retry-deadline", str(retry_deadline)]
    return subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, **d.env("brain")})


def test_an_aba_episode_runs_across_the_hosts(deployment: Deployment) -> None:
    proc = _rollout(deployment, 1, 1000)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err[-3000:]
    (ep,) = json.loads(out)["episodes"]
    assert not ep["reason"].startswith("error") and ep["interventions"] > 0, ep
    live = deployment.live()
    served = {m: sum(v for k, v in live[m]["served"].items() if k != "status") for m in ("matcher-m1", "matcher-m2")}
    assert sum(served.values()) >= ep["interventions"], (served, ep["interventions"])  # retrieval on the matcher hosts


def _served(live: dict[str, dict], instance: str, key: str) -> int:
    return int(live.get(instance, {}).get("served", {}).get(key, 0))


def _wait_started(d: Deployment, resets_before: int, proc: subprocess.Popen, timeout: float = 120) -> None:
    """Until the rollout's first episode is under way (the sim served one more reset)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        if _served(d.live(), "sim-0", "reset") > resets_before:
            return
        time.sleep(0.5)
    pytest.fail(f"the rollout's first episode did not start within {timeout:.0f} s (exit {proc.poll()})")


#: run in the robot host: prints "ready" once subscribed to the sim's observations, then "obs" at the first one
_WATCH_OBS = """
import sys, threading
from aba_runtime.transport import client_config, open_session
from aba_proto import Keys
session = open_session(client_config(sys.argv[1]))
seen = threading.Event()
sub = session.declare_subscriber(Keys(sys.argv[2]).sim_obs, lambda _sample: seen.set())
print("ready", flush=True)
print("obs" if seen.wait(float(sys.argv[3])) else "none", flush=True)
session.close()
"""


def _obs_watcher(d: Deployment, timeout: float = 240) -> subprocess.Popen:
    """A subscriber in the robot host that says at once when the sim publishes an observation
    (an episode is under way); polling the monitor instead takes seconds per look."""
    argv = ["ip", "netns", "exec", d.hosts.ns["robot"], sys.executable, "-c", _WATCH_OBS, d.endpoint("robot"),
            d.namespace, str(timeout)]
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                            env={**os.environ, **d.env("monitor")})
    assert proc.stdout is not None and proc.stdout.readline().strip() == "ready", "the observation watcher did not start"
    return proc


def _finish(proc: subprocess.Popen, timeout: float) -> tuple[str, str]:
    try:
        return proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)


def test_a_partitioned_matcher_host_is_passed_over_and_serves_again_when_healed(deployment: Deployment) -> None:
    """Mid-run, m1's link goes down. The pool passes m1 over once a request there times out (its
    token may outlive the cut by a lease or more), the episodes finish on m2, and the accounting
    balances: every request answered once, m2 served exactly what the pool says it answered, m1
    no more than it was sent. Healed, the same m1 process rejoins and serves the next run."""
    d = deployment
    before = d.live()
    proc = _rollout(d, 3, 1010)
    try:
        _wait_started(d, _served(before, "sim-0", "reset"), proc)
        time.sleep(2.0)  # inside the first episode, both workers in the pool
        d.hosts.cut("m1")
        out, err = _finish(proc, 420)
    finally:
        d.hosts.heal("m1")
    assert proc.returncode == 0, err[-3000:]
    doc = json.loads(out)
    episodes, acc = doc["episodes"], doc["matcher_pool"]
    assert len(episodes) == 3 and all(not e["reason"].startswith("error") for e in episodes), episodes
    print("pool accounting across the partition:", acc)
    assert acc["requests"] == acc["answered"] > 0 and acc["failed"] == acc["in_progress"] == 0, acc  # none lost
    assert sum(acc["answered_by"].values()) == acc["answered"], acc  # none answered twice
    after = d.wait_live({"matcher-m1", "matcher-m2"}, 120)  # healed: the same worker process, back
    assert after["matcher-m1"]["pid"] == before["matcher-m1"]["pid"] and after["matcher-m1"]["state"] == "ready"
    m1 = _served(after, "matcher-m1", "match") - _served(before, "matcher-m1", "match")
    m2 = _served(after, "matcher-m2", "match") - _served(before, "matcher-m2", "match")
    assert m2 == acc["answered_by"].get("matcher-m2", 0), (m2, acc)
    assert acc["answered_by"].get("matcher-m1", 0) <= m1 <= acc["sent"].get("matcher-m1", 0), (m1, acc)
    assert acc["unanswered"].get("matcher-m2", 0) == 0 and acc["unanswered"].get("matcher-m1", 0) <= 3, acc

    proc = _rollout(d, 2, 1013)  # the healed worker serves again
    out, err = _finish(proc, 300)
    assert proc.returncode == 0, err[-3000:]
    again = d.live()
    assert _served(again, "matcher-m1", "match") > _served(after, "matcher-m1", "match"), json.loads(out)["matcher_pool"]
    d.hosts.check()


def test_the_robot_host_cut_off_ends_its_episode_saying_the_link_is_lost(deployment: Deployment) -> None:
    """The robot host (controller, sim, policy, detector, expert) cut from the router inside an
    episode: the episode ends within a bounded time with a record that says the link was lost,
    the command exits 1, nothing hangs; healed, every service is back."""
    d = deployment
    watcher = _obs_watcher(d)
    proc = _rollout(d, 1, 1020, retry_deadline=30)
    try:
        # cut at the episode's first observation: a pencil episode takes 3-11 s, so the cut lands
        # inside it (the monitor's status, polled through the router, takes seconds per look)
        assert watcher.stdout is not None and watcher.stdout.readline().strip() == "obs", "no episode started"
        t0 = time.monotonic()
        d.hosts.cut("robot")
        out, err = _finish(proc, 240)  # bounded: the lease notices the lost link, the retries end
    finally:
        d.hosts.heal("robot")
        _finish(watcher, 10)
    took = time.monotonic() - t0
    (ep,) = json.loads(out)["episodes"]
    assert "lost its link to the router" in ep["reason"], (ep["reason"], err[-4000:])
    assert proc.returncode == 1 and took < 240, took
    print(f"the cut episode ended {took:.1f} s after the cut: {ep['reason']}")
    d.wait_live({"sim-0", "policy-0", "detector-0", "expert-0", "matcher-m1", "matcher-m2"}, 120)
    d.hosts.check()
