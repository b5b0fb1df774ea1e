"""Congestion control of the services' publications follows the key table: the streams a
consumer waits for (and the expert's questions and answers) block, the monitor streams drop."""

from __future__ import annotations

import zenoh

from aba_proto.keys import SPEC
from aba_runtime.transport import client_config, free_port, hub_config, open_session, tcp_endpoint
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


def test_background_puts_go_out_in_order_and_all_before_close() -> None:
    """The sim's steps publish on the outbox thread: a burst arrives whole and in order, with each
    observation's server timing, and close() sends what is still queued before the session goes."""
    import threading
    import time

    import numpy as np

    from aba_proto import Observation, decode
    from aba_proto.timing import unpack_service_time

    port = free_port()
    hub = open_session(hub_config(port))
    sim = SimService(client_config(tcp_endpoint("127.0.0.1", port)), namespace="outbox")
    got: list[tuple[int, float | None]] = []
    done = threading.Event()

    def on(sample: zenoh.Sample) -> None:
        att = sample.attachment
        got.append((decode(sample.payload.to_bytes(), Observation).step,
                    unpack_service_time(att.to_bytes() if att is not None else None)))
        if len(got) == 200:
            done.set()

    sub = hub.declare_subscriber(sim.keys.sim_obs, on)
    try:
        sim.start()
        pub = sim.publisher(SPEC.sim_obs, background=True)
        deadline = time.monotonic() + 10
        while not sim.publishers[sim.keys.sim_obs].matching_status.matching:  # the hub has the subscriber
            assert time.monotonic() < deadline, "the subscriber never matched"
            time.sleep(0.02)
        images = {"front": np.zeros((8, 8, 3), np.uint8)}
        for step in range(200):
            pub(Observation("ep", step, 0.1 * step, proprio=np.zeros(10, np.float32), images=images),
                time.perf_counter())
    finally:
        sim.close()  # drains the outbox first
    assert done.wait(10), f"{len(got)} of 200 arrived"
    assert [s for s, _ in got] == list(range(200)) and all(t is not None and t >= 0 for _, t in got)
    sub.undeclare()
    hub.close()
