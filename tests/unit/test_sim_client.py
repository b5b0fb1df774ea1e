"""SimClient's observations: it takes only its episode's, in order, drops malformed payloads and
those of other episodes, stops where the episode ends, and sums its steps' server timings. A real
hub on loopback stands in for the sim's side (the client's code is under test, not the sim's)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from aba_proto import Keys, Observation
from aba_proto.timing import pack_service_time
from aba_runtime.clients import ServiceError, SimClient, take_service_s
from aba_runtime.transport import client_config, free_port, hub_config, open_session, tcp_endpoint


def _obs(episode: str, step: int) -> bytes:
    return Observation(episode, step, sim_time=0.05 * step, proprio=np.full(10, step, np.float32),
                       images={"front": np.full((8, 8, 3), step, np.uint8)}, done=step == 3).encode()


def test_collect_takes_this_episodes_observations_with_their_timing() -> None:
    port = free_port()
    hub = open_session(hub_config(port))
    sim_side = open_session(client_config(tcp_endpoint("127.0.0.1", port)))
    keys = Keys(f"t{port}")
    client = SimClient(hub, keys, timeout=2.0)
    try:
        client._episode = "ep-a"  # as reset sets it (reset itself needs a sim)
        deadline = time.monotonic() + 10.0  # until the sim's side knows of the subscriber (bounded)
        while client._obs.empty():
            assert time.monotonic() < deadline, "the client's subscriber never got a put"
            sim_side.put(keys.sim_obs, _obs("ep-a", 0))  # step 0: before the chunk, skipped by collect
            time.sleep(0.05)
        for payload in (_obs("ep-b", 1), b"\x81\xa4junk", _obs("ep-a", 1), _obs("ep-b", 2), _obs("ep-a", 2),
                        _obs("ep-a", 3)):
            sim_side.put(keys.sim_obs, payload, attachment=pack_service_time(0.004))
        got = client.collect(0, 5)  # the episode ends at step 3, inside the 5 asked for
        assert [(o.episode_id, o.step) for o in got] == [("ep-a", 1), ("ep-a", 2), ("ep-a", 3)]
        assert got[-1].done and int(got[1].images["front"][0, 0, 0]) == 2
        served = take_service_s()
        assert served is not None and served == pytest.approx(3 * 0.004, abs=1e-5)
        client.timeout = 0.3
        with pytest.raises(ServiceError, match="no observation for step 4"):  # nothing more of ep-a
            client.collect(3, 1)
    finally:
        client.close()
        sim_side.close()
        hub.close()
