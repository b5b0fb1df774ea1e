"""The launcher and `aba up`: all services come up, answer status, survive garbage, stop cleanly."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import uuid

import msgpack
import pytest
import zenoh

from aba_proto import SERVICES, ActionChunk, ErrorReply, Keys, ServiceStatus, decode
from aba_proto.messages import Embedding
from aba_runtime.launcher import Launcher, LaunchError
from aba_runtime.supervision import default_specs
from aba_runtime.transport import client_config, free_port, open_session

from ..conftest import ROOT, make_launcher
from ..support import process_gone, wait_alive

ABA = [sys.executable, "-m", "aba"]


def _statuses(session: zenoh.Session, keys: Keys) -> list[ServiceStatus]:
    replies = session.get(keys.status_all, target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
                          timeout=5.0)
    return [decode(r.ok.payload.to_bytes(), ServiceStatus) for r in replies if r.ok is not None]


def test_up_check_brings_up_every_service_and_exits_0() -> None:
    port, ns = free_port(), f"t{uuid.uuid4().hex[:8]}"
    t0 = time.monotonic()
    # `aba up --check` waits at most its --timeout (30 s) for the services; the subprocess bound is a hang guard
    # (start-up time is not measured here: the matcher workers load both tasks' ID side first)
    res = subprocess.run([*ABA, "up", "--check", "--port", str(port), "--namespace", ns, "--timeout", "60"],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    elapsed = time.monotonic() - t0
    assert res.returncode == 0, f"after {elapsed:.1f} s: " + res.stdout + res.stderr
    for name in SERVICES:
        assert f"{name}-0" in res.stdout


def test_sigint_stops_everything_and_leaves_no_process() -> None:
    port, ns = free_port(), f"t{uuid.uuid4().hex[:8]}"
    proc = subprocess.Popen([*ABA, "up", "--port", str(port), "--namespace", ns, "--quiet"], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, cwd=ROOT, start_new_session=True)
    try:
        assert proc.stdout is not None
        deadline = time.monotonic() + 60
        for line in proc.stdout:
            if "all services up" in line:
                break
            assert time.monotonic() < deadline, "aba up did not come up"
        session = open_session(client_config(f"tcp/127.0.0.1:{port}"))
        try:
            pids = [s.pid for s in _statuses(session, Keys(ns))]
        finally:
            session.close()
        assert len(pids) == len(SERVICES)
        os.kill(proc.pid, signal.SIGINT)
        proc.wait(timeout=20)
        assert proc.returncode == 0
        deadline = time.monotonic() + 10
        while not all(process_gone(p) for p in pids) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert [p for p in pids if not process_gone(p)] == []
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_launcher_names_a_service_that_does_not_come_up() -> None:
    launcher = Launcher(namespace=f"t{uuid.uuid4().hex[:8]}", port=free_port(),
                        specs=default_specs(1, {"expert": ["--bogus-flag"]}))
    with launcher, pytest.raises(LaunchError, match="expert-0 exited with code 2"):
        launcher.wait_ready(120)  # it raises as soon as it sees the exit; the others cold-start meanwhile


def test_port_in_use_gives_a_clear_error() -> None:
    with make_launcher() as first:
        res = subprocess.run([*ABA, "up", "--check", "--port", str(first.port)], capture_output=True, text=True,
                             timeout=60, cwd=ROOT)
    assert res.returncode == 1
    assert f"port {first.port}" in res.stdout and "already in use" in res.stdout


@pytest.mark.parametrize("argv", [["up", "--bogus"], ["up", "--matchers", "0"], ["up", "--port", "notaport"], ["nosuchcommand"]])
def test_bad_cli_flags_exit_2(argv: list[str]) -> None:
    res = subprocess.run([*ABA, *argv], capture_output=True, text=True, timeout=30, cwd=ROOT)
    assert res.returncode == 2, res.stdout + res.stderr


@pytest.mark.parametrize("service", SERVICES)
def test_service_entry_point_rejects_bad_flags(service: str) -> None:
    for argv in (["--bogus"], ["--mode", "broker"], ["--namespace", "a/b"]):
        res = subprocess.run([sys.executable, "-m", f"services.{service}", *argv], capture_output=True, text=True,
                             timeout=30, cwd=ROOT)
        assert res.returncode == 2, (argv, res.stderr)
        assert "usage" in res.stderr.lower()


GARBAGE = [
    b"",
    b"\x00\xff\xfe garbage",
    msgpack.packb({"type": "Nope", "v": 1, "body": {}}),
    msgpack.packb([1, 2, 3]),
    Embedding("e", 0, z=__import__("numpy").zeros(3, "float32")).encode(),  # valid, but the wrong type anywhere
]


def test_every_service_survives_garbage_on_every_key(system: Launcher, client: zenoh.Session) -> None:
    before = {s.instance_id: s for s in _statuses(client, system.keys)}
    assert set(before) == {f"{n}-0" for n in SERVICES}
    sent = 0
    for status in before.values():
        for key in status.keys:
            for payload in GARBAGE:
                client.put(key, payload)
                replies = list(client.get(key, payload=payload, timeout=5.0))
                sent += 1
                for r in replies:  # a queryable answers garbage with an ErrorReply; status takes only no payload
                    if payload == b"" and key.endswith("/status"):
                        assert r.ok is not None, key
                    elif payload:
                        assert r.err is not None, (key, payload[:20])
                        decode(r.err.payload.to_bytes(), ErrorReply)
    # a valid ActionChunk for a different, unknown episode on a random service key must not crash anything either
    chunk = ActionChunk("unknown-episode", 0, actions=__import__("numpy").zeros((4, 10), "float32"), n_execute=2).encode()
    for status in before.values():
        for key in status.keys:
            client.put(key, chunk)
    time.sleep(0.5)
    after = {s.instance_id: s for s in _statuses(client, system.keys)}
    assert set(after) == set(before), "a service stopped answering after garbage"
    assert sent > 0
    for iid, st in after.items():
        assert st.pid == before[iid].pid and st.state == "ready"
        if len(st.keys) > 1:  # a service with keys beyond status decoded, refused and counted the garbage
            assert sum(st.rejected.values()) > 0, iid
        assert all(p.poll() is None for p in system.procs.values())


def test_services_attach_to_an_external_router() -> None:
    """`aba up --router`: the launcher is a client too; a separate router process routes."""
    from aba_runtime.transport import hub_config

    port = free_port()
    router = open_session(hub_config(port))  # stands in for zenohd: a router in another session
    try:
        launcher = Launcher(namespace=f"t{uuid.uuid4().hex[:8]}", router=f"tcp/127.0.0.1:{port}",
                            specs=default_specs(1))
        with launcher:
            launcher.wait_ready(60)
            assert {s.instance_id for s in launcher.statuses()} == {f"{n}-0" for n in SERVICES}
    finally:
        router.close()


def test_cli_help_lists_subcommands() -> None:
    res = subprocess.run([*ABA, "--help"], capture_output=True, text=True, timeout=30, cwd=ROOT)
    assert res.returncode == 0 and "up" in res.stdout
    res = subprocess.run([*ABA, "up", "--help"], capture_output=True, text=True, timeout=30, cwd=ROOT)
    assert res.returncode == 0 and "--check" in res.stdout


def test_a_burst_of_sigterms_still_ends_a_service() -> None:
    """The stop handler only records the signal: one that took a lock (Event.set) deadlocked when
    a second SIGTERM landed inside the first handler — a launcher's SIGTERM then the parent-death
    one — and the process never exited (seen as leftover services after `aba lab eval` was stopped)."""
    from aba_runtime.transport import hub_config

    port = free_port()
    hub = open_session(hub_config(port))
    try:
        for trial in range(5):
            ns = f"burst{uuid.uuid4().hex[:6]}"
            p = subprocess.Popen([sys.executable, "-m", "services.expert", "--connect", f"tcp/127.0.0.1:{port}",
                                  "--namespace", ns], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            try:
                wait_alive(hub, Keys(ns), "expert", 60)
                for _ in range(200):  # only the process started here, by its pid
                    try:
                        os.kill(p.pid, signal.SIGTERM)
                    except ProcessLookupError:
                        break
                # 45 s: a stop waits up to 30 s for the expert's proposals warm-up (WARM_UP_JOIN_S)
                assert p.wait(45) == 0, f"trial {trial}: exit code {p.returncode}"
            finally:
                if p.poll() is None:
                    p.kill()
                    p.wait(10)
    finally:
        hub.close()
