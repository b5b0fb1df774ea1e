"""The hand-off loop (aba.app.handoff) through every real service over Zenoh: the same episode as
the query loop, call for call (the same plans, verdicts, retrievals and questions to the expert);
and a chain that fails at a hop comes back with the hop's reason instead of timing out."""

from __future__ import annotations

import dataclasses
import queue
import uuid
from pathlib import Path

import numpy as np
import pytest
import zenoh

from aba.app.rollout import AbaConfig, run_episode
from aba.runtime.clients import HandoffClient, MatcherPool, ServiceError
from aba.runtime.launcher import Launcher, default_specs
from aba.runtime.transport import client_config, free_port, open_session
from aba_proto import ActionChunk, Handoff, Keys, ServiceStatus, decode

from ..conftest import CPUS

ROOT = Path(__file__).resolve().parents[2]
CKPT = ROOT / "checkpoints"
TASK = "object-in-cup"


@pytest.fixture(scope="module")
def system():
    extra = {"policy": ["--checkpoints", str(CKPT)], "detector": ["--checkpoints", str(CKPT)],
             "matcher": ["--checkpoints", str(CKPT), "--preload", TASK]}
    with Launcher(namespace=f"t{uuid.uuid4().hex[:10]}", port=free_port(), specs=default_specs(1, extra),
                  cpus=CPUS) as launcher:
        launcher.wait_ready(120)
        session = open_session(client_config(launcher.endpoint))
        keys = Keys(launcher.namespace)
        pool = MatcherPool(session, keys)
        pool.wait_for(1, timeout=30)
        yield session, keys, pool
        pool.close()
        session.close()


def _hops(system) -> dict[str, float]:
    """Every service's hand-off hops served so far, by hop."""
    session, keys, _ = system
    out: dict[str, float] = {}
    for reply in session.get(keys.status_all, target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
                             timeout=10):
        for k, v in decode(reply.ok.payload.to_bytes(), ServiceStatus).stats.items():
            if k.startswith("hops:"):
                out[k[5:]] = out.get(k[5:], 0.0) + v
    return out


def _episode(system, condition: str, seed: int, handoff: bool) -> tuple:
    session, keys, pool = system
    chunks: list = []
    obs: list = []
    rec = run_episode(session, keys, TASK, condition, seed, "aba", pool=pool, timeout=30,
                      config=AbaConfig(handoff=handoff), on_chunk=chunks.append, on_obs=obs.append)
    return rec, chunks, obs


@pytest.mark.parametrize("condition", ["pencil", "pen"])  # OOD (the expert asked, ẑ), nominal
def test_the_handoff_loop_runs_the_query_loops_episode(system, condition: str) -> None:
    seed = 5201  # a validation seed
    before = _hops(system)
    rq, cq, oq = _episode(system, condition, seed, False)
    assert _hops(system) == before  # the query loop hands nothing on
    rh, ch, oh = _episode(system, condition, seed, True)
    hops = {k: v - before.get(k, 0.0) for k, v in _hops(system).items()}
    assert hops["act"] == hops["execute"] == rh.chunks and hops["encode"] == hops["score"] == rh.chunks  # + the first verdict
    assert hops.get("match", 0.0) == rh.interventions
    assert not rq.reason.startswith("error") and not rh.reason.startswith("error"), (rq.reason, rh.reason)
    for field in ("success", "steps", "chunks", "ood_chunks", "interventions", "feedback_requests", "subgoals",
                  "retrievals", "relaxed_matches"):
        assert getattr(rh, field) == getattr(rq, field), field
    def decisions(chunks: list) -> list:
        return [(c.step, c.ood, round(c.score, 5), c.description, c.asked,
                 None if c.match is None else c.match.traj_ids.tolist()) for c in chunks]

    assert decisions(ch) == decisions(cq)
    assert [o.step for o in oh] == [o.step for o in oq]
    for a, b in zip(oh, oq, strict=True):  # the same physics: the same proprioception at every step
        np.testing.assert_allclose(a.proprio, b.proprio, atol=1e-5)
    if condition == "pencil":
        assert rh.interventions > 0 and rh.feedback_requests >= 1


def test_a_failing_hop_comes_back_with_its_reason(system) -> None:
    session, keys, _pool = system
    hand = HandoffClient(session, keys, timeout=20)
    try:
        chain = Handoff("bad-1", "no-such-episode", TASK, hand.id, ["execute", "encode"], 0,
                        chunk=ActionChunk("no-such-episode", 0, actions=np.zeros((1, 10), np.float32), n_execute=1))
        with pytest.raises(ServiceError, match="hand-off hop execute: ActionChunk for an episode"):
            hand.run(chain)
        with pytest.raises(ServiceError, match="the act hop needs z"):
            hand.run(dataclasses.replace(chain, chain_id="bad-2", route=["act"]))
    finally:
        hand.close()


def test_vanilla_runs_the_query_loop_even_when_the_handoff_loop_is_asked_for(system) -> None:
    session, keys, pool = system
    before = _hops(system)
    rec = run_episode(session, keys, TASK, "pen", 5200, "vanilla", pool=pool, config=AbaConfig(handoff=True))
    assert not rec.reason.startswith("error") and rec.chunks > 0, rec.reason
    assert _hops(system) == before


def test_bad_hand_offs_are_refused_and_the_services_go_on(system) -> None:
    session, keys, _pool = system
    got: queue.SimpleQueue = queue.SimpleQueue()
    sub = session.declare_subscriber(keys.loop_result("probe-1"), lambda s: got.put(decode(s.payload.to_bytes(), Handoff)))
    try:
        session.put(keys.policy_handoff, b"not msgpack at all")  # not a Handoff: rejected and logged, nothing back
        wrong = Handoff("w1", "ep", TASK, "probe-1", ["act"], 0, z=np.zeros((2, 4), np.float32))
        session.put(keys.detector_handoff, wrong.encode())  # a hop the detector does not serve: back, with why
        back = got.get(timeout=10)
        assert back.chain_id == "w1" and back.failed_hop == "act" and back.error is not None
        assert "not served here (only score)" in back.error.reason
    finally:
        sub.undeclare()
    statuses = {}
    for reply in session.get(keys.status_all, target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
                             timeout=10):
        st = decode(reply.ok.payload.to_bytes(), ServiceStatus)
        statuses[st.service] = st
    assert any("msgpack" in reason for reason in statuses["policy"].rejected), statuses["policy"].rejected
    assert any("not served here" in reason for reason in statuses["detector"].rejected)
    rec, _, _ = _episode(system, "pencil", 5202, True)  # and the loop runs on
    assert not rec.reason.startswith("error") and rec.interventions > 0, rec.reason
