"""A service whose setup fails closes what it opened and raises: no session, token or thread is
left to keep the process alive (a real hub on loopback)."""

from __future__ import annotations

import threading

import pytest

from aba_runtime.service import Service
from aba_runtime.transport import client_config, free_port, hub_config, open_session, tcp_endpoint


class _Broken(Service):
    name = "policy"

    def setup(self) -> None:
        raise AttributeError("a bug in setup")


def test_a_failed_setup_closes_the_session_and_raises() -> None:
    port = free_port()
    hub = open_session(hub_config(port))
    try:
        svc = _Broken(client_config(tcp_endpoint("127.0.0.1", port)), "t1", "policy-x")
        with pytest.raises(AttributeError, match="a bug in setup"):
            svc.start()
        assert svc.state == "stopping" and svc.session is not None and svc.session.is_closed()
        assert not any(t.name.startswith("policy") and t.is_alive() for t in threading.enumerate())
    finally:
        hub.close()
