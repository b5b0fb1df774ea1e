"""Congestion control of the services' publications follows the key table: the streams a
consumer waits for (and the expert's questions and answers) block, the monitor streams drop."""

from __future__ import annotations

import zenoh

from aba.runtime.transport import client_config, free_port, hub_config, open_session, tcp_endpoint
from aba_proto.keys import SPEC
from services.detector.service import DetectorService
from services.sim.service import SimService


def test_each_publisher_has_the_delivery_of_its_key_table_entry() -> None:
    port = free_port()
    hub = open_session(hub_config(port))
    sim = SimService(client_config(tcp_endpoint("127.0.0.1", port)), namespace="pubtest")
    det = DetectorService(client_config(tcp_endpoint("127.0.0.1", port)), namespace="pubtest", checkpoints="nowhere")
    try:
        sim.start()
        det.start()
        block, drop = zenoh.CongestionControl.BLOCK, zenoh.CongestionControl.DROP
        assert sim.publishers[sim.keys.sim_obs].congestion_control == block
        assert sim.publishers[sim.keys.sim_episode].congestion_control == block
        assert det.publishers[det.keys.detector_verdict].congestion_control == drop
        assert SPEC.sim_obs.delivery == "block" and SPEC.detector_verdict.delivery == "drop"
        assert SPEC.expert_log.delivery == "block"  # a few per episode: a monitor must not miss an answer
    finally:
        sim.close()
        det.close()
        hub.close()
