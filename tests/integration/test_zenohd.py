"""The real router: `zenohd` 1.10.2 (what compose.yaml runs) with `deploy/zenohd.json5`: TLS-only
links, access control and user/password authentication, with secrets made at test time by
`aba credentials --tls`. `.ci/run` builds it (`cargo install zenohd --version
1.10.2 --locked`, cached); elsewhere these tests skip, saying so.

- the whole system under `aba up --router … --credentials DIR` (each service authenticates as its
  role) runs an episode through the router;
- a session without credentials, or with a wrong password, cannot connect; neither can a plain-TCP
  client, nor a TLS client that does not know the CA;
- a session with monitor or expert credentials publishes an ActionChunk and queries sim/reset:
  the router drops both, the sim's episode and step counts do not change, and the error names the role;
- each role declares only its own services' liveliness tokens and status queryables;
- a router restart mid-run is survived by the next episode.

Real processes, real Zenoh on 127.0.0.1 only; credentials are generated at test time; every process
is ended by its pid, every wait is bounded."""

from __future__ import annotations

import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from aba.credentials import write_credentials, write_tls
from aba.loop.rollout import run_episode
from aba_proto import SERVICES, ActionChunk, Keys, Observation, ResetRequest, ServiceStatus, decode
from aba_runtime.clients import ServiceError, query
from aba_runtime.launcher import Launcher
from aba_runtime.retry import RetryPolicy
from aba_runtime.supervision import RestartPolicy
from aba_runtime.transport import (
    Credentials,
    TransportConfig,
    TransportError,
    client_config,
    free_port,
    open_session,
)
from aba_runtime.zenohd import ZENOHD_VERSION, deploy_overrides, find_zenohd, zenohd_argv

from ..conftest import shipped_launcher
from ..support import until

TASK, CONDITION = "sweep-trash", "paper"


zenohd_binary = find_zenohd
pytestmark = pytest.mark.skipif(zenohd_binary() is None, reason=f"zenohd {ZENOHD_VERSION} is not built here "
                                "(`.ci/run` builds it with `cargo install zenohd --version 1.10.2 --locked`)")


class Router:
    """zenohd on a free loopback port with the deploy config, TLS keys and users from ``secrets``."""

    def __init__(self, secrets_dir: Path, log: Path) -> None:
        self.port, self.secrets, self.log = free_port(), secrets_dir, log
        self.proc: subprocess.Popen | None = None

    @property
    def endpoint(self) -> str:
        return f"tls/127.0.0.1:{self.port}"

    def start(self) -> None:
        binary = zenohd_binary()
        assert binary is not None
        self.proc = subprocess.Popen(zenohd_argv(binary, deploy_overrides(self.endpoint, self.secrets)),
                                     stdout=self.log.open("a"), stderr=subprocess.STDOUT)
        until("zenohd listening", self._listening, 30)

    def _listening(self) -> bool:
        assert self.proc is not None
        if self.proc.poll() is not None:
            pytest.fail(f"zenohd exited with {self.proc.returncode}:\n{self.log.read_text()[-3000:]}")
        import socket

        with socket.socket() as s:
            return s.connect_ex(("127.0.0.1", self.port)) == 0

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)


@pytest.fixture(scope="module")
def creds(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`aba credentials --tls`: a user:password file per role, the router's dictionary, a CA and
    the router's certificate (made here, random)."""
    d = tmp_path_factory.mktemp("creds")
    write_credentials(d)
    write_tls(d, ["127.0.0.1", "localhost"], days=1)
    return d


@pytest.fixture(scope="module")
def router(creds: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Router]:
    r = Router(creds, tmp_path_factory.mktemp("zenohd") / "zenohd.log")
    r.start()
    yield r
    r.kill()


@pytest.fixture(scope="module")
def system(router: Router, creds: Path) -> Iterator[Launcher]:
    launcher = shipped_launcher(router=router.endpoint, credentials=creds, tls_ca=str(creds / "ca.pem"),
                                restart=RestartPolicy(mode="on-failure"))
    with launcher:
        launcher.wait_ready(180)
        yield launcher


def _role(creds: Path, role: str) -> Credentials:
    user, _, password = (creds / role).read_text().strip().partition(":")
    return Credentials(user, password)


def _session(router: Router, creds: Path, role: str) -> zenoh.Session:
    return open_session(client_config(router.endpoint, credentials=_role(creds, role), tls_ca=str(creds / "ca.pem")))


def _sim_counts(session: zenoh.Session, keys: Keys) -> tuple[float, float, int]:
    """The sim's episodes and steps so far, and how many messages it has refused."""
    replies = list(session.get(keys.status("sim", "sim-0"), timeout=10.0))
    st = decode(replies[0].ok.payload.to_bytes(), ServiceStatus)
    return st.stats.get("episodes", 0.0), st.stats.get("steps", 0.0), sum(st.rejected.values())


def test_an_episode_runs_through_zenohd_with_access_control(system: Launcher, router: Router, creds: Path) -> None:
    session = _session(router, creds, "brain")
    try:
        rec = run_episode(session, system.keys, TASK, CONDITION, 1000, timeout=60)
        assert rec.steps > 0 and not rec.reason.startswith("error"), rec.reason
        assert {s.service for s in system.statuses()} == {"sim", "policy", "detector", "matcher", "expert"}
    finally:
        session.close()


def test_a_session_without_or_with_wrong_credentials_cannot_connect(router: Router, creds: Path) -> None:
    ca = str(creds / "ca.pem")
    open_session(client_config(router.endpoint, credentials=_role(creds, "monitor"), tls_ca=ca)).close()  # control
    with pytest.raises(TransportError):
        open_session(TransportConfig(mode="client", connect=(router.endpoint,), tls_ca=ca)).close()  # no credentials
    with pytest.raises(TransportError, match="check the credentials"):
        open_session(client_config(router.endpoint, credentials=Credentials("brain", "not-the-password"),
                                   tls_ca=ca)).close()


def test_a_tls_only_router_refuses_plain_tcp_and_an_unknown_ca(router: Router, creds: Path) -> None:
    brain = _role(creds, "brain")
    with pytest.raises(TransportError):  # the right credentials over plain TCP
        open_session(client_config(f"tcp/127.0.0.1:{router.port}", credentials=brain, tls_ca=None)).close()
    other = creds.parent / "other-ca"
    write_tls(other, ["127.0.0.1"], days=1)  # a CA that did not sign the router's certificate
    with pytest.raises(TransportError):
        open_session(client_config(router.endpoint, credentials=brain, tls_ca=str(other / "ca.pem"))).close()


@pytest.mark.parametrize("role", ["monitor", "expert"])
def test_only_brain_commands_the_sim(system: Launcher, router: Router, creds: Path, role: str) -> None:
    brain = _session(router, creds, "brain")
    other = _session(router, creds, role)
    keys = system.keys
    try:
        before = _sim_counts(brain, keys)
        # a reset query and an action chunk from the wrong role: the router drops both
        replies = list(other.get(keys.sim_reset, payload=ResetRequest(f"intruder-{role}", TASK, CONDITION, 1).encode(),
                                 timeout=3.0))
        assert all(r.ok is None for r in replies), "the sim answered a reset from a non-brain role"
        with pytest.raises(ServiceError, match=f"connected as '{role}'.*may not be allowed to query"):
            query(other, keys.sim_reset, ResetRequest(f"intruder-{role}", TASK, CONDITION, 1), Observation, timeout=3.0)
        chunk = ActionChunk(f"intruder-{role}", 0, actions=np.zeros((4, 10), np.float32), n_execute=4)
        for _ in range(5):
            other.put(keys.sim_action, chunk.encode())
        assert _sim_counts(other, keys) == before  # it may still read the sim's status; nothing reached the sim
        # the control: the same chunk from brain reaches the sim (refused there: no such episode, and counted)
        brain.put(keys.sim_action, chunk.encode())
        until("brain's chunk refused by the sim", lambda: _sim_counts(brain, keys)[2] > before[2], 10)
        assert _sim_counts(brain, keys)[:2] == before[:2]
    finally:
        other.close()
        brain.close()


#: the services whose liveliness tokens and status keys each role may declare (deploy/zenohd.json5)
OWN_SERVICES = {"robot": {"sim"}, "brain": {"policy", "detector", "matcher"}, "expert": {"expert"}, "monitor": set()}


@pytest.mark.parametrize("role", sorted(OWN_SERVICES))
def test_each_role_declares_only_its_own_tokens_and_status(router: Router, creds: Path, role: str) -> None:
    """A role tries a liveliness token and a status queryable for every service (a duplicate of a
    live sim's token among them): the router keeps only its own services', drops the rest."""
    keys = Keys(f"acl-{role}")
    intruder = f"intruder-{role}"
    watcher, other = _session(router, creds, "brain"), _session(router, creds, role)
    declared = []
    try:
        for service in SERVICES:
            declared.append(other.liveliness().declare_token(keys.alive(service, intruder)))
            declared.append(other.liveliness().declare_token(keys.alive(service, "sim-0" if service == "sim" else "0")))
            declared.append(other.declare_queryable(keys.status(service, intruder),
                                                    lambda q, k=keys.status(service, intruder): q.reply(k, b"forged")))

        def tokens() -> set[str]:
            return {str(r.ok.key_expr) for r in watcher.liveliness().get(keys.alive_all, timeout=3.0) if r.ok}

        def answered(service: str) -> bool:
            return any(r.ok is not None for r in watcher.get(keys.status(service, intruder), timeout=2.0))

        own = OWN_SERVICES[role]
        expected = {keys.alive(s, i) for s in own for i in (intruder, "sim-0" if s == "sim" else "0")}
        if own:  # the control: the role's own declarations do reach the watcher (and so would the rest)
            until(f"{role}'s own tokens seen", lambda: expected <= tokens(), 15)
            assert all(answered(s) for s in own)
        else:  # nothing of its own to wait for: give the router time to pass on what it would
            time.sleep(2.0)
        assert tokens() == expected, f"{role} declared another role's liveliness token"
        forged = [s for s in SERVICES if s not in own and answered(s)]
        assert forged == [], f"{role} served the status of {forged}"
        # nor does it answer a wildcard status query (what monitors ask) for another role's service
        wild = {str(r.ok.key_expr) for r in watcher.get(keys.status_all, target=zenoh.QueryTarget.ALL, timeout=2.0)
                if r.ok is not None and r.ok.payload.to_bytes() == b"forged"}
        assert wild == {keys.status(s, intruder) for s in own}
    finally:
        for d in declared:
            d.undeclare()
        other.close()
        watcher.close()


def test_a_zenohd_restart_is_survived_by_the_next_episode(system: Launcher, router: Router, creds: Path) -> None:
    pids = {iid: p.pid for iid, p in system.procs.items()}
    router.kill()
    router.start()
    until("every token back", lambda: {(s.service, s.instance_id) for s in system.specs} <= system.alive, 60)
    session = _session(router, creds, "brain")
    try:
        rec = run_episode(session, system.keys, TASK, CONDITION, 1001, timeout=60,
                          retry=RetryPolicy(retry_deadline_s=60.0))
        assert rec.steps > 0 and not rec.reason.startswith("error"), rec.reason
    finally:
        session.close()
    assert {iid: p.pid for iid, p in system.procs.items()} == pids  # reconnected, not restarted


def test_the_deployment_benchmark_measures_both_routers_side_by_side() -> None:
    from aba_lab.bench.deploy import SIZES, run

    doc = run(rounds=10, warmup=2)
    for router in ("hub", "zenohd"):
        for size in SIZES:
            r = doc["round_trip_ms"][router][size]
            assert 0 < r["p50"] <= r["p99"]
    assert set(doc["overhead_ms"]) == set(SIZES)  # a difference, whatever its sign on a noisy machine
