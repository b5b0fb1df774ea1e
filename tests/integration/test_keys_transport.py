"""Key names, the generated KEYS.md, and transport configuration errors."""

from __future__ import annotations

import os
import socket
import subprocess
import sys

import pytest

from aba_runtime.transport import TransportError, hub_config, open_session

from ..conftest import ROOT

_THREADS_OF_A_SESSION = """
import os
from aba_runtime.transport import TransportError, free_port, hub_config, open_session
try:
    s = open_session(hub_config(free_port()))
except TransportError as exc:
    print("TransportError:", exc)
    raise SystemExit(3)
print(os.environ["ZENOH_RUNTIME"])
print(" ".join(sorted({open(f"/proc/self/task/{t}/comm").read().strip() for t in os.listdir("/proc/self/task")})))
s.close()
"""


def _session_in_a_fresh_process(layout: str | None) -> subprocess.CompletedProcess[str]:
    """Zenoh reads its runtime layout once per process, so each case needs its own."""
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    if layout is not None:
        env["ZENOH_RUNTIME"] = layout
    return subprocess.run([sys.executable, "-c", _THREADS_OF_A_SESSION], env=env, cwd=ROOT, capture_output=True,
                          text=True, timeout=60)


@pytest.mark.parametrize("layout", [None, "", "  "])
def test_the_runtime_layout_runs_net_and_acceptor_tasks_on_the_rx_threads(layout: str | None) -> None:
    from aba_runtime.transport import ZENOH_RUNTIME

    out = _session_in_a_fresh_process(layout)
    assert out.returncode == 0, out.stderr
    value, threads = out.stdout.splitlines()
    assert value == ZENOH_RUNTIME
    names = threads.split()
    assert any(n.startswith("rx-") for n in names), names
    assert not any(n.startswith(("net-", "acc-")) for n in names), names


def test_a_runtime_layout_the_user_set_is_kept_and_a_bad_one_is_named() -> None:
    own = _session_in_a_fresh_process("(rx: (worker_threads: 1))")
    assert own.returncode == 0, own.stderr
    value, threads = own.stdout.splitlines()
    assert value == "(rx: (worker_threads: 1))"
    assert "net-0" in threads.split() and "rx-1" not in threads.split()
    bad = _session_in_a_fresh_process("(bogus")
    assert bad.returncode == 3, bad.stdout + bad.stderr
    assert "Zenoh could not start its runtimes" in bad.stdout and "ZENOH_RUNTIME is '(bogus'" in bad.stdout


def test_port_in_use_is_named() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(TransportError, match=f"port {port} .*already in use"):
            open_session(hub_config(port))


def test_link_lost_asks_zenoh_and_probes_the_endpoints_the_session_was_opened_with() -> None:
    """A session whose router Zenoh still lists, but which nothing accepts connections for any
    more at its endpoints, has lost its link (a partition seen only by a query's timeout)."""
    from aba_runtime import transport
    from aba_runtime.transport import client_config, free_port, link_lost

    port = free_port()
    hub = open_session(hub_config(port))
    client = open_session(client_config(f"tcp/127.0.0.1:{port}"))
    try:
        assert not link_lost(hub) and not link_lost(client)
        zid = str(client.info.zid())
        assert transport._CONNECT[zid] == (f"tcp/127.0.0.1:{port}",)
        transport._CONNECT[zid] = (f"tcp/127.0.0.1:{free_port()}",)  # as if the router had gone from there
        assert link_lost(client, probe_timeout=0.5)
    finally:
        client.close()
        hub.close()
