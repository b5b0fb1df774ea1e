"""Congestion control of the services' publications: must-deliver streams block, monitors drop."""

from __future__ import annotations

import zenoh

from aba.runtime.transport import client_config, free_port, hub_config, open_session, tcp_endpoint
from services.sim.service import SimService


def test_the_sims_observation_and_episode_streams_block_and_monitor_streams_drop() -> None:
    port = free_port()
    hub = open_session(hub_config(port))
    sim = SimService(client_config(tcp_endpoint("127.0.0.1", port)), namespace="pubtest")
    try:
        sim.start()
        pubs = {str(p.key_expr): p for p in sim._declared if isinstance(p, zenoh.Publisher)}
        assert pubs[sim.keys.sim_obs].congestion_control == zenoh.CongestionControl.BLOCK
        assert pubs[sim.keys.sim_episode].congestion_control == zenoh.CongestionControl.BLOCK
        sim.publisher("aba/pubtest/monitor")  # the default: a monitor wants the newest sample
        last = [p for p in sim._declared if isinstance(p, zenoh.Publisher)][-1]
        assert last.congestion_control == zenoh.CongestionControl.DROP
    finally:
        sim.close()
        hub.close()
