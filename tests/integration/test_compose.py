"""compose.yaml on a real container engine: podman with podman-compose (``.ci/run`` installs them
from Debian). With the images ``deploy/images.sh`` builds (a Debian rootfs from mmdebstrap, the
cargo-built zenohd: no registry needed) and credentials made at test time:

- ``compose up``: the router and every service's container, 3 matcher replicas;
- a 2-episode ABA rollout from the host, through TLS, as ``brain``;
- ``aba monitor --once`` as ``monitor`` lists every service;
- a ``kill -9`` of one matcher container's process: the engine restarts it, its worker is back
  within 15 s, and a rollout succeeds;
- ``compose down`` leaves no container and no network of the project behind.

Skips, saying why, where podman, podman-compose, mmdebstrap or zenohd are missing. The router's
port is published on 127.0.0.1 only; every process this test ends is a container process it
started, by its pid; every wait is bounded."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from aba.credentials import write_credentials, write_tls
from aba.loop.rollout import run_episode
from aba_proto import SERVICES, Keys
from aba_runtime.pool import MatcherPool
from aba_runtime.transport import client_config, free_port, load_credentials, open_session
from aba_runtime.zenohd import find_zenohd

from ..conftest import ROOT
from ..support import until

MISSING = [t for t in ("podman", "podman-compose", "mmdebstrap") if shutil.which(t) is None]
pytestmark = [
    pytest.mark.skipif(bool(MISSING), reason=f"{', '.join(MISSING)} not installed (`.ci/run` installs them)"),
    pytest.mark.skipif(find_zenohd() is None, reason="zenohd 1.10.2 is not built here (`.ci/run` builds it)"),
]
TASK, CONDITION = "object-in-cup", "pencil"
MATCHERS = 3  # compose.yaml's replicas


def _engine_env() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("CONTAINERS_CONF", str(ROOT / "deploy" / "podman" / "containers.conf"))
    return env


def _podman(*args: str, timeout: float = 60) -> str:
    out = subprocess.run(["podman", *args], capture_output=True, text=True, timeout=timeout, env=_engine_env())
    assert out.returncode == 0, f"podman {' '.join(args)}: {out.stderr[-2000:]}"
    return out.stdout


@pytest.fixture(scope="module")
def images() -> dict:
    """deploy/images.sh (the base once per machine; the rest from the layer cache when unchanged)."""
    report = ROOT / "runs" / "images.json"
    out = subprocess.run(["bash", "deploy/images.sh", "--zenohd", str(find_zenohd()), "--report", str(report)],
                         cwd=ROOT, capture_output=True, text=True, timeout=1500,
                         env={**_engine_env(), "PYTHON": sys.executable})
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    return json.loads(report.read_text())


class Compose:
    """One compose project on a free loopback port, with its own credentials."""

    def __init__(self, secrets_dir: Path) -> None:
        self.project, self.port, self.secrets = f"abat{uuid.uuid4().hex[:8]}", free_port(), secrets_dir
        self.env = {**_engine_env(), "ABA_SECRETS": str(secrets_dir), "ABA_ZENOH_PORT": str(self.port),
                    "ABA_ZENOHD_IMAGE": "localhost/aba-zenohd:1.10.2"}
        self.keys = Keys("sim0")

    def run(self, *args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
        return subprocess.run(["podman-compose", "-p", self.project, *args], cwd=ROOT, capture_output=True,
                              text=True, timeout=timeout, env=self.env)

    @property
    def endpoint(self) -> str:
        return f"tls/127.0.0.1:{self.port}"

    def session(self, role: str) -> zenoh.Session:
        return open_session(client_config(self.endpoint, credentials=load_credentials(self.secrets / role),
                                          tls_ca=str(self.secrets / "ca.pem")))

    def containers(self) -> list[str]:
        return [n for n in _podman("ps", "-a", "--format", "{{.Names}}").split() if n.startswith(f"{self.project}_")]

    def networks(self) -> list[str]:
        return [n for n in _podman("network", "ls", "--format", "{{.Name}}").split() if n.startswith(self.project)]

    def down(self) -> None:
        self.run("down", timeout=180)
        for net in self.networks():  # podman-compose 1.0.3 leaves the project's network behind
            _podman("network", "rm", "-f", net)


@pytest.fixture(scope="module")
def compose(images: dict, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Compose]:
    secrets_dir = tmp_path_factory.mktemp("compose-secrets")
    write_credentials(secrets_dir)
    write_tls(secrets_dir)  # valid for 127.0.0.1, localhost and zenohd (the router's name in compose)
    c = Compose(secrets_dir)
    try:
        up = c.run("up", "-d")
        assert up.returncode == 0, up.stdout[-3000:] + up.stderr[-3000:]
        yield c
    finally:
        c.down()
    assert c.containers() == [] and c.networks() == [], "compose down left something behind"


def _live(c: Compose) -> set[str]:
    s = c.session("brain")
    try:
        return {c.keys.parse_alive(str(r.ok.key_expr))[0] for r in s.liveliness().get(c.keys.alive_all, timeout=3)
                if r.ok is not None}
    finally:
        s.close()


def _rollout(c: Compose, seeds: list[int]) -> list:
    session = c.session("brain")
    pool = MatcherPool(session, c.keys)
    try:
        pool.wait_for(1, timeout=60)
        return [run_episode(session, c.keys, TASK, CONDITION, seed, "aba", pool=pool, timeout=60) for seed in seeds]
    finally:
        pool.close()
        session.close()


def test_the_images_carry_no_torch_and_stay_small(images: dict) -> None:
    sizes = {i["tag"]: i["bytes"] for i in images["images"]}
    assert sizes["localhost/aba:slim"] <= 1e9 and sizes["localhost/aba:sim"] <= 1e9
    assert sizes["localhost/aba:policy"] <= 2e9
    for tag in ("slim", "sim", "policy"):
        listing = _podman("run", "--rm", "--network", "none", f"localhost/aba:{tag}", "python", "-c",
                          "import importlib.util as u; print(u.find_spec('torch') is None)")
        assert listing.strip() == "True", f"aba:{tag} has torch"


def test_compose_up_a_rollout_through_tls_the_monitor_and_a_killed_matcher(compose: Compose) -> None:
    until("every service live", lambda: set(SERVICES) <= _live(compose), 180)
    recs = _rollout(compose, [0, 1])
    assert all(not r.reason.startswith("error") for r in recs), [r.reason for r in recs]
    assert sum(r.success for r in recs) >= 1 and all(r.feedback_requests >= 1 for r in recs)

    monitor = subprocess.run([sys.executable, "-m", "aba", "monitor", "--connect", compose.endpoint, "--once"],
                             cwd=ROOT, capture_output=True, text=True, timeout=120,
                             env={**os.environ, "ABA_ZENOH_CREDENTIALS": str(compose.secrets / "monitor"),
                                  "ABA_ZENOH_TLS_CA": str(compose.secrets / "ca.pem"), "COLUMNS": "200"})
    assert monitor.returncode == 0, monitor.stderr
    assert all(service in monitor.stdout for service in SERVICES), monitor.stdout

    victim = f"{compose.project}_matcher_1"
    pid = int(_podman("inspect", "--format", "{{.State.Pid}}", victim).strip())
    worker = compose.keys.alive("matcher", f"matcher-{_podman('inspect', '--format', '{{.Config.Hostname}}', victim).strip()}-1")
    events: list[str] = []
    watcher = compose.session("monitor")
    sub = watcher.liveliness().declare_subscriber(
        compose.keys.alive_of("matcher"), lambda s: events.append(f"{'PUT' if s.kind == zenoh.SampleKind.PUT else 'DELETE'} {s.key_expr}"))
    try:
        os.kill(pid, signal.SIGKILL)  # the container's own process, which this test's compose up started
        until("the killed matcher's token gone", lambda: f"DELETE {worker}" in events, 15)
        gone = events.index(f"DELETE {worker}")
        until("the killed matcher's worker back", lambda: f"PUT {worker}" in events[gone:], 15)
    finally:
        sub.undeclare()
        watcher.close()
    (rec,) = _rollout(compose, [2])
    assert not rec.reason.startswith("error") and rec.success, rec.reason
