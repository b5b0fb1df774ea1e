"""Key names, the generated KEYS.md, and transport configuration errors."""

from __future__ import annotations

from dataclasses import replace

import pytest

from aba_proto import Keys, OODVerdict
from aba_proto.keys import KEY_TABLE, SERVICES, SPEC, KeySpec, keys_markdown
from aba_runtime.pool import LeastLoaded
from aba_runtime.transport import TransportConfig, hub_config

from ..conftest import ROOT


def test_keys_md_is_generated_from_the_key_table() -> None:
    assert (ROOT / "proto" / "KEYS.md").read_text() == keys_markdown(), "regenerate: python -m aba_proto.keys > proto/KEYS.md"


def test_key_layout_and_parsing() -> None:
    k = Keys("robot7")
    assert k.alive("matcher", "matcher-3") == "aba/robot7/alive/matcher/matcher-3"
    assert k.parse_alive("aba/robot7/alive/matcher/matcher-3") == ("matcher", "matcher-3")
    assert k.parse_alive("aba/other/alive/matcher/matcher-3") is None
    assert k.status("sim", "sim-0") == "aba/robot7/sim/sim-0/status"
    assert k.matcher_match("m-1") == k.expr(SPEC.matcher_match, id="m-1") == "aba/robot7/matcher/m-1/match"
    assert k.sim_obs == "aba/robot7/sim/obs"
    with pytest.raises(ValueError, match="invalid instance id"):
        k.matcher_match("a/b")
    with pytest.raises(TypeError, match="takes parameters"):
        k.expr(SPEC.status, "sim")


def test_every_key_table_entry_is_complete_and_each_service_declares_its_own() -> None:
    for spec in KEY_TABLE:
        assert spec.kind != "queryable" or spec.reply is not None
        assert spec.kind != "publisher" or spec.delivery in ("block", "drop")
        assert spec.declared_by in SERVICES or spec.declared_by.startswith(("every", "each"))
    with pytest.raises(ValueError, match="delivery"):
        KeySpec("x", "aba/<ns>/x", "publisher", "sim", "a stream without a policy", messages=(OODVerdict,))


@pytest.mark.parametrize("bad", ["", "a/b", "*", "**", "$x", "@v", "a b", "x" * 80])
def test_bad_namespace_is_refused(bad: str) -> None:
    with pytest.raises(ValueError, match="invalid namespace"):
        Keys(bad)


def test_bad_endpoint_and_mode_are_refused() -> None:
    with pytest.raises(ValueError, match="endpoint"):
        TransportConfig(connect=("localhost:7447",))
    with pytest.raises(ValueError, match="mode"):
        TransportConfig(mode="broker")


def test_shared_memory_stays_on_unless_turned_off() -> None:
    """Large payloads travel through shared memory between local processes; off is a choice."""
    assert hub_config(7447).to_zenoh().get_json("transport/shared_memory/enabled") == "true"
    assert TransportConfig(shared_memory=False).to_zenoh().get_json("transport/shared_memory/enabled") == "false"
    extra = TransportConfig(extra={"transport/shared_memory/enabled": "false"})  # extra is applied last
    assert extra.to_zenoh().get_json("transport/shared_memory/enabled") == "false"


def test_the_pool_sends_to_the_least_loaded_worker() -> None:
    """Dispatch rule of MatcherPool: fewest requests in flight first, ties round-robin, a pick
    counts as in flight at once; a worker to avoid (it failed) is skipped while others are live."""
    rule, live = LeastLoaded(), ["m0", "m1", "m2"]
    first = [rule.pick(live, set()) for _ in range(3)]
    assert sorted(first) == ["m0", "m1", "m2"]  # three concurrent callers land on three workers
    assert rule.inflight == {"m0": 1, "m1": 1, "m2": 1}
    rule.inflight["m1"] = 0  # m1 answered
    assert rule.pick(live, set()) == "m1"
    rule.inflight.update({"m0": 0, "m1": 0, "m2": 0})
    assert rule.pick(live, {"m0", "m1"}) == "m2"
    assert rule.pick(["m0"], {"m0"}) == "m0"  # every worker failed once: try them again
    assert rule.pick([], set()) is None
    rule.inflight.update({"m0": 0, "m1": 0, "m2": 0})
    lone = []
    for _ in range(6):  # one caller at a time still spreads over every worker
        w = rule.pick(live, set())
        rule.inflight[w] -= 1
        lone.append(w)
    assert sorted(lone) == ["m0", "m0", "m1", "m1", "m2", "m2"]


class _Refuser:
    """A TCP port on 127.0.0.1 that accepts connections and closes them at once: a router that is
    there (its port open) but opens no session."""

    def __init__(self) -> None:
        import socket
        import threading

        self.sock = socket.create_server(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port, self.stop = self.sock.getsockname()[1], threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        for _ in range(10_000):  # bounded: 0.2 s per idle turn
            if self.stop.is_set():
                return
            try:
                conn, _ = self.sock.accept()
            except OSError:
                continue
            conn.close()

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        self.sock.close()


def test_a_router_that_refuses_twice_is_an_error_and_one_still_starting_is_joined() -> None:
    """A port that accepts connections but opens no session: refused, named, after one more try
    0.5 s later. The same port taken over by a real hub during that half second (a router that was
    still starting): the second try joins it."""
    from aba_runtime.transport import TransportError, client_config, hub_config, open_session, tcp_endpoint

    waits: list[float] = []
    refuser = _Refuser()
    try:
        tc = replace(client_config(tcp_endpoint("127.0.0.1", refuser.port)), connect_wait_s=20.0)
        with pytest.raises(TransportError, match="cannot open a Zenoh client session"):
            open_session(tc, sleep=waits.append)
        assert waits == [0.5], waits
    finally:
        refuser.close()

    refuser, hub = _Refuser(), []

    def start_the_hub(s: float) -> None:  # the router finishes starting meanwhile
        waits.append(s)
        refuser.close()
        hub.append(open_session(hub_config(refuser.port)))

    try:
        tc = replace(client_config(tcp_endpoint("127.0.0.1", refuser.port)), connect_wait_s=20.0)
        open_session(tc, sleep=start_the_hub).close()
        assert waits == [0.5, 0.5] and len(hub) == 1
    finally:
        refuser.close()
        for h in hub:
            h.close()


def test_a_client_waits_for_an_unreachable_router_with_back_off() -> None:
    """Nothing listens on the port: the client tries again (0.5 s doubling to 5 s) for its
    connect wait, then names the endpoint and how long it tried; without a wait it fails at once."""
    from aba_runtime.transport import TransportError, client_config, free_port, open_session

    now = [0.0]
    waits: list[float] = []

    def sleep(s: float) -> None:
        waits.append(s)
        now[0] += s

    ep = f"tcp/127.0.0.1:{free_port()}"
    tc = replace(client_config(ep), connect_wait_s=20.0)
    with pytest.raises(TransportError, match=r"no router reachable at tcp/127\.0\.0\.1:\d+ after 20 s"):
        open_session(tc, sleep=sleep, clock=lambda: now[0])
    assert waits == [0.5, 1.0, 2.0, 4.0, 5.0, 5.0, 2.5], waits
    with pytest.raises(TransportError, match="cannot open a Zenoh client session"):
        open_session(client_config(ep), sleep=sleep, clock=lambda: now[0])
    assert len(waits) == 7  # no wait: no retry
    with pytest.raises(ValueError, match="connect wait"):
        replace(client_config(ep), connect_wait_s=-1.0)
