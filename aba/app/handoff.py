"""The hand-off loop: a chunk's calls handed from service to service (``AbaConfig.handoff``).

In the query loop (:mod:`aba.app.rollout`) the controller makes each call of a chunk itself and
each service answers it: encode, detect, match (on OOD), act, execute: five round trips through
the hub, each waking the controller and a service that slept meanwhile. In the hand-off loop
the controller sends one :class:`~aba_proto.Handoff` per chunk along a route,

    [match →] act → execute → encode → score → back to the controller,

and each service hands its result on to the next (keys ``*/handoff``, ``proto/KEYS.md``): about
one one-way leg per call instead of a round trip (``aba bench stack`` measures both loops, and
their floors). What is decided stays in the controller, as in the query loop:

* it decides on the verdict the chain brought back: act on z, or match and act on ẑ;
* a first match that the query loop would follow with more calls (the expert's question, a
  shadow retrieval) comes back to it (``stopped``); it goes on by queries exactly as the query
  loop does (:meth:`Intervention.refine`) and sends the rest of the chain from ``act``;
* it keeps the record; the observations come to it on ``sim/obs`` as ever.

The episodes are the query loop's: the same calls with the same inputs in the same order (the
first chunk's encode and verdict are a chain of their own, ``encode → score``;
``tests/integration/test_handoff.py`` compares the two loops' records). Vanilla, which goes on without verdicts, always runs the query loop.

Recovery: a chain is sent once (it executes a chunk). One that fails for a reason worth another
try — a service on its route went away while it was on its way (its liveliness token ended),
it did not come back in time, a hop was busy — is not sent again: that chunk goes on by queries,
retried on a restarted instance as in the query loop, and the next chunk by a chain again
(:func:`run_chunks`; ``tests/integration/test_recovery.py`` kills services mid-episode in both
loops). A refusal (a bad request) ends the episode with its reason, as a query's does.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from aba.runtime.clients import HandoffClient, HandoffError, MatcherPool
from aba_proto import Handoff, MatchReply, Observation
from aba_proto.spaces import embedding_to_act

from .episode import ChunkInfo
from .rollout import _Chunks, _stack, configured_execute

log = logging.getLogger(__name__)

#: a chunk's route when it acts on z (nominal) or after its match (OOD)
ROUTE = ("act", "execute", "encode", "score")


@dataclass
class _Progress:
    """What one chunk has got so far: its final match (OOD), whether the expert was asked, the
    chain that executed it once back, and its planning time (ms)."""

    reply: MatchReply | None = None
    asked: bool = False
    result: Handoff | None = None
    plan_ms: float = 0.0


def _by_chain(loop: _Chunks, pool: MatcherPool, hand: HandoffClient, obs: Observation, z: np.ndarray, info: ChunkInfo,
              history: int, seed: int, got: _Progress) -> None:
    """The chunk at ``obs`` (z (To, D), its verdict ``info``) by hand-off chains, into ``got``;
    HandoffError where a chain fails (``got`` then says how far it came)."""
    inter = loop.inter
    assert inter is not None
    n = configured_execute(loop.config, intervened=info.ood)
    chain = Handoff(f"{loop.episode_id}-{obs.step}", loop.episode_id, inter.task, hand.id, list(ROUTE), obs.step,
                    seed=seed, n_execute=n or 0, source=loop.method.name, history=history, z=z,
                    current_proprio=loop.config.current_proprio)
    if info.ood:
        worker = pool.choose()
        if worker is None:
            raise HandoffError("no matcher worker is live", "unavailable")
        chain = dataclasses.replace(chain, route=["match", *ROUTE], matcher=worker,
                                    match=inter.request(obs, z[-1], inter.first_text()),
                                    stop_above_entropy=inter.stop_above_entropy())
    result = hand.run(chain)
    if info.ood:
        assert result.match_reply is not None
        got.plan_ms = result.service_us.get("match", 0) / 1e3
        t1 = time.perf_counter()
        got.reply, got.asked = inter.refine(obs, z[-1], inter.matched(result.match_reply, got.plan_ms))
        got.plan_ms += (time.perf_counter() - t1) * 1e3
        if result.stopped:  # the rest of the chain, from act, on the final match's ẑ
            assert got.reply.z_hat is not None
            result = hand.run(dataclasses.replace(
                result, chain_id=f"{chain.chain_id}-r", route=result.route,
                z=embedding_to_act(got.reply.z_hat, z, loop.config.current_proprio),
                match=None, matcher="", stopped="", stop_above_entropy=None, service_us={}))
    got.plan_ms += result.service_us.get("act", 0) / 1e3
    got.result = result


def _first_verdict(loop: _Chunks, hand: HandoffClient, obs: Observation,
                   history: deque[Observation]) -> tuple[np.ndarray, ChunkInfo]:
    """The first chunk's z (To, D) and verdict: a chain ``encode → score`` with the episode's first
    observations; by queries where it fails for a reason worth another try."""
    assert loop.inter is not None
    chain = Handoff(f"{loop.episode_id}-{obs.step}-v", loop.episode_id, loop.inter.task, hand.id, ["encode", "score"],
                    obs.step, history=len(history), observations=[dataclasses.replace(o, segmentation=None)
                                                                  for o in history])
    try:
        result = hand.run(chain)
    except HandoffError as exc:
        if not exc.retryable:
            raise
        loop.handoff_recoveries += 1
        log.warning("%s step %d: %s; the first verdict by queries", loop.episode_id, obs.step, exc)
        z = loop.policy.encode(*_stack(history))
        return z, loop.verdict(obs.step, z[-1])
    assert result.z is not None and result.verdict is not None
    return result.z, loop.count(result.verdict)


def run_chunks(loop: _Chunks, pool: MatcherPool | None, obs: Observation, history: deque[Observation],
               noise_seed: Callable[[int], int], on_obs: Callable[[Observation], None] | None,
               on_chunk: Callable[[ChunkInfo], None] | None, latencies: list[float]) -> Observation:
    """Run an episode's chunks from its first observation ``obs`` (``history``: the first one
    repeated To times) to its end by hand-off chains; its last observation. ``latencies`` gets
    each chunk's planning time (ms: the match and act hops' own time, and the controller's calls
    between them).

    A chain that fails for a reason worth another try (a service on its way went away, it timed
    out, a hop was busy: ``RetryPolicy``'s codes) is not sent again: the chunk goes on by queries,
    as the query loop makes it, from what the chain brought back (a first match). Those queries
    are retried on a restarted instance as ever; the plan is the same one (the same z and noise),
    and the sim runs a chunk only at its start step, so where the chain's chunk ran already the
    sim refuses the second and its observations are the chunk's. ``loop.handoff_recoveries``
    counts these chunks."""
    hand, inter = loop.handoff, loop.inter
    if hand is None:
        raise ValueError("the hand-off loop needs the episode's HandoffClient (zenoh_clients(..., handoff=True))")
    if inter is None or pool is None:
        raise ValueError("the hand-off loop runs the intervention methods (with a matcher pool)")
    z, info = _first_verdict(loop, hand, obs, history)
    while not obs.done:
        got = _Progress()
        try:
            _by_chain(loop, pool, hand, obs, z, info, len(history), noise_seed(obs.step), got)
        except HandoffError as exc:
            if not exc.retryable:
                raise
            loop.handoff_recoveries += 1
            log.warning("%s step %d: %s; the chunk goes on by queries", loop.episode_id, obs.step, exc)
            first = exc.result.match_reply if exc.result is not None else None
            if info.ood and got.reply is None:
                t1 = time.perf_counter()
                got.reply, got.asked = (inter.retrieve(obs, z[-1]) if first is None else
                                        inter.refine(obs, z[-1], inter.matched(first, 0.0)))
                got.plan_ms = (time.perf_counter() - t1) * 1e3
        if info.ood:
            assert got.reply is not None
            loop.rec.interventions += 1
            info.match, info.description, info.asked = got.reply, inter.description, got.asked
        plan = None
        if got.result is None:  # by queries: the same plan, and the sim's chunk (run once, at its start step)
            t1 = time.perf_counter()
            z_in = embedding_to_act(got.reply.z_hat, z, loop.config.current_proprio) if got.reply is not None else z
            plan = loop.policy.act_from_embeddings(z_in[None], seed=noise_seed(obs.step))
            got.plan_ms += (time.perf_counter() - t1) * 1e3
        latencies.append(got.plan_ms)
        if on_chunk is not None:
            on_chunk(info)
        if plan is not None:
            chunk = loop.execute(obs, plan, info)
        else:
            assert got.result is not None and got.result.chunk is not None
            chunk = loop.sim.collect(obs.step, got.result.chunk.n_execute)
        for o in chunk:
            history.append(o)
            if on_obs is not None:
                on_obs(o)
        obs = chunk[-1]
        if obs.done:
            break
        if got.result is not None and not got.result.done:
            assert got.result.z is not None and got.result.verdict is not None
            z, info = got.result.z, loop.count(got.result.verdict)
        else:
            z = loop.policy.encode(*_stack(history))
            info = loop.verdict(obs.step, z[-1])
    return obs
