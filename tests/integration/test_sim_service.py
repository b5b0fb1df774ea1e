"""The sim service over real Zenoh: a scripted episode replayed through the service reproduces the
in-process episode exactly (same seed → same episode, across the process boundary)."""

from __future__ import annotations

import time

import numpy as np
import pytest
import zenoh

from aba_proto import ActionChunk
from aba_runtime.clients import ServiceError, SimClient, take_service_s
from aba_runtime.launcher import Launcher
from services.sim.env import AbaSimEnv


def _scripted_episode(task: str, condition: str, seed: int) -> tuple[dict, np.ndarray, dict]:
    env = AbaSimEnv(task, condition)
    first, _ = env.reset(seed=seed)
    demo = env.demonstrator()
    actions = []
    while True:
        a = demo.act()
        actions.append(a)
        _obs, _r, terminated, truncated, _info = env.step(a)
        if terminated or truncated:
            break
    summary = env.episode_summary()
    env.close()
    return first, np.asarray(actions, np.float32), summary


@pytest.mark.parametrize(("task", "condition"), [("sweep-trash", "mms"), ("object-in-cup", "pen")])
def test_replayed_demo_over_zenoh_matches_in_process(system: Launcher, client: zenoh.Session, task: str,
                                                     condition: str) -> None:
    first, actions, expected = _scripted_episode(task, condition, seed=11)
    assert expected["success"]
    sim = SimClient(client, system.keys)
    try:
        obs = sim.reset("ep-1", task, condition, seed=11)
        for cam, img in first["images"].items():
            np.testing.assert_array_equal(obs.images[cam], img)
        np.testing.assert_array_equal(obs.proprio, first["proprio"])
        step, n = obs.step, 8
        for start in range(0, len(actions), n):
            chunk = actions[start:start + n]
            t0 = time.perf_counter()
            got = sim.execute(ActionChunk("ep-1", step, actions=chunk, n_execute=len(chunk), source="scripted"))
            wall = time.perf_counter() - t0
            # every observation carried its step's server timing; the chunk's sum is inside its wall time
            served = take_service_s()
            assert served is not None and 0 < served < wall
            assert [o.step for o in got] == list(range(step + 1, step + 1 + len(got)))
            step = got[-1].step
            if got[-1].done:
                break
        summary = sim.summary()
        assert summary.success and summary.subgoals == {k: bool(v) for k, v in expected["subgoals"].items()}
        assert summary.steps == expected["steps"]
    finally:
        sim.close()


def test_bad_resets_and_stale_chunks_are_refused(system: Launcher, client: zenoh.Session) -> None:
    sim = SimClient(client, system.keys, timeout=120.0)  # the first real reset builds the scene (cold sim)
    try:
        with pytest.raises(ServiceError, match="paper") as info:  # the error lists valid names
            sim.reset("ep-x", "sweep-trash", "no-such-condition", seed=0)
        assert info.value.code == "unknown-name"
        with pytest.raises(ServiceError):
            sim.reset("ep-x", "no-such-task", "paper", seed=0)
        obs = sim.reset("ep-2", "sweep-trash", "paper", seed=0)
        stale = ActionChunk("ep-2", obs.step + 5, actions=np.zeros((2, 10), np.float32), n_execute=2)
        sim.timeout = 3.0  # a stale chunk gets no observation: waiting for one ends at this timeout
        with pytest.raises(ServiceError, match="no observation"):
            sim.execute(stale)
        nan = np.full((1, 10), np.nan, np.float32)
        got = sim.execute(ActionChunk("ep-2", obs.step, actions=nan, n_execute=1))  # rejected, target held
        assert got[0].step == obs.step + 1 and np.all(np.isfinite(got[0].proprio))
    finally:
        sim.close()
    st = {s.service: s for s in system.statuses()}["sim"]
    assert any("stale" in reason for reason in st.rejected)


def test_every_payload_declares_msgpack_and_its_message_type(system: Launcher, client: zenoh.Session) -> None:
    """What a third-party subscriber (a plain Zenoh session, no aba_proto) sees: each sample's
    and reply's encoding names msgpack and the message type, so it can tell what it gets."""
    from aba_proto import ActionChunk, ErrorReply, Observation, ServiceStatus, encoding_of
    from aba_runtime.transport import client_config

    plain = zenoh.open(client_config(system.endpoint).to_zenoh())
    seen: dict[str, set[str]] = {}
    sub = plain.declare_subscriber(f"aba/{system.namespace}/**",
                                   lambda s: seen.setdefault(str(s.key_expr), set()).add(str(s.encoding)))
    sim = SimClient(client, system.keys, timeout=120.0)
    try:
        obs = sim.reset("ep-enc", "sweep-trash", "paper", seed=3)
        sim.execute(ActionChunk("ep-enc", obs.step, actions=np.zeros((2, 10), np.float32), n_execute=2))
        status = list(plain.get(system.keys.status("sim", "sim-0"), timeout=10.0))
        refused = list(plain.get(system.keys.sim_reset, payload=b"\x00", timeout=10.0))
        deadline = time.monotonic() + 10
        while system.keys.sim_action not in seen and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        sim.close()
        sub.undeclare()
        plain.close()
    assert seen[system.keys.sim_obs] == {encoding_of(Observation)}
    assert seen[system.keys.sim_action] == {encoding_of(ActionChunk)}
    assert encoding_of(Observation) == "application/msgpack;aba.Observation;v=1"
    assert [str(r.ok.encoding) for r in status] == [encoding_of(ServiceStatus)]
    assert [str(r.err.encoding) for r in refused] == [encoding_of(ErrorReply)]
