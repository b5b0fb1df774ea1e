"""Across hosts for real: the router, the robot and two matcher hosts in network namespaces of
their own (``tests.hosts``), joined to the router's by veth links only (checked before anything
starts, removed after), with `zenohd` 1.10.2 and `deploy/zenohd.json5`'s TLS and access control.

- one ABA episode runs across them: the robot host's controller, sim, policy, detector and expert;
  retrieval on the matcher hosts;
- (opt-in, ``ABA_PARTITION_TESTS=1``: not yet reliable) a partition: mid-run, the link of one
  matcher host goes down — the pool stops using that worker once its token goes and the episodes
  finish on the other host; the link comes back: the worker rejoins. The robot host cut from the
  router mid-episode: the controller reports the lost link within a bounded time and the episode's
  record says so. Both passed in some runs here; in others the router still listed the cut
  worker's liveliness token 60 s after the cut (its lease is 10 s), and the robot-host cut landed
  between episodes. Until that is understood they do not run in CI.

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

from aba.app.credentials import write_credentials, write_tls
from aba.runtime.transport import CREDENTIALS_ENV, TLS_CA_ENV
from aba.runtime.zenohd import deploy_overrides, zenohd_argv

from ..hosts import Hosts, unavailable
from .test_zenohd import zenohd_binary

ROOT = Path(__file__).resolve().parents[2]
CKPT = ROOT / "checkpoints"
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
        argv = ["ip", "netns", "exec", self.hosts.ns["robot"], sys.executable, "-m", "aba.app.cli", *args]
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
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            live = self.live()
            if (instances <= set(live)) if present else not (instances & set(live)):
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
        hosts.run("router", zenohd_argv(zenohd_binary(), deploy_overrides(f"tls/0.0.0.0:{PORT}", secrets)), "zenohd")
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


def _rollout(d: Deployment, episodes: int, seed: int) -> subprocess.Popen:
    argv = ["ip", "netns", "exec", d.hosts.ns["robot"], sys.executable, "-m", "aba.app.cli", "rollout", "--task", TASK,
            "--condition", CONDITION, "--method", "aba", "--episodes", str(episodes), "--seed", str(seed),
            "--connect", d.endpoint("robot"), "--namespace", d.namespace, "--json", "--retry-deadline", "90"]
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


partition = pytest.mark.skipif(os.environ.get("ABA_PARTITION_TESTS") != "1",
                               reason="partition tests are opt-in (ABA_PARTITION_TESTS=1): not yet reliable, see the "
                                      "module docstring")


@partition
def test_a_partitioned_matcher_host_is_left_and_rejoins_when_healed(deployment: Deployment) -> None:
    d = deployment
    proc = _rollout(d, 3, 1010)
    try:
        time.sleep(8.0)  # the first episode under way, both workers in the pool
        d.hosts.cut("m1")
        d.wait_live({"matcher-m1"}, 60, present=False)  # its token goes once its lease ends
        out, err = proc.communicate(timeout=420)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        d.hosts.heal("m1")
    assert proc.returncode == 0, err[-3000:]
    episodes = json.loads(out)["episodes"]
    assert len(episodes) == 3 and all(not e["reason"].startswith("error") for e in episodes), episodes
    live = d.wait_live({"matcher-m1", "matcher-m2"}, 90)  # healed: the same worker process rejoins
    assert live["matcher-m1"]["state"] == "ready"
    d.hosts.check()


@partition
def test_the_robot_host_cut_off_ends_its_episode_saying_the_link_is_lost(deployment: Deployment) -> None:
    d = deployment
    proc = _rollout(d, 3, 1020)
    t0 = time.monotonic()
    try:
        time.sleep(3.0)  # inside the first episode (an episode takes ~5-10 s here)
        d.hosts.cut("robot")
        out, _err = proc.communicate(timeout=240)  # bounded: the lease notices the lost link, the retries end
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        d.hosts.heal("robot")
    episodes = json.loads(out)["episodes"]
    assert any("lost its link to the router" in e["reason"] for e in episodes), [e["reason"] for e in episodes]
    assert proc.returncode == 1 and time.monotonic() - t0 < 240
    d.wait_live({"sim-0", "policy-0", "detector-0", "expert-0", "matcher-m1", "matcher-m2"}, 120)
