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
first chunk's encode and verdict are queries; ``tests/integration/test_handoff.py`` compares
the two loops' records). Vanilla, which goes on without verdicts, always runs the query loop.

Recovery: a chain is sent once (it executes a chunk). One that fails (a hop's error, carried
back) or does not come back within the timeout ends the episode with the reason, as a query
does once its retries are spent; the query loop's retries on a restarted instance are not
repeated here — run the query loop (the default) where services may die mid-episode.
"""

from __future__ import annotations

import dataclasses
import time
from collections import deque
from collections.abc import Callable

import numpy as np

from aba.runtime.clients import MatcherPool, ServiceError
from aba_proto import Handoff, Observation
from aba_proto.spaces import PROPRIO_DIM

from .episode import ChunkInfo
from .rollout import _Chunks, _stack, configured_execute

#: a chunk's route when it acts on z (nominal) or after its match (OOD)
ROUTE = ("act", "execute", "encode", "score")


def _z_in(loop: _Chunks, reply_z_hat: np.ndarray, z: np.ndarray) -> np.ndarray:
    """ẑ to act on, as the query loop makes it (``current_proprio`` splices z's proprioception)."""
    z_in = np.asarray(reply_z_hat, np.float32).copy()
    if loop.config.current_proprio:
        z_in[:, -PROPRIO_DIM:] = z[:, -PROPRIO_DIM:]
    return z_in


def run_chunks(loop: _Chunks, pool: MatcherPool | None, obs: Observation, history: deque[Observation],
               noise_seed: Callable[[int], int], on_obs: Callable[[Observation], None] | None,
               on_chunk: Callable[[ChunkInfo], None] | None, latencies: list[float]) -> Observation:
    """Run an episode's chunks from its first observation ``obs`` (``history``: the first one
    repeated To times) to its end by hand-off chains; its last observation. ``latencies`` gets
    each chunk's planning time (ms: the match and act hops' own time, and the controller's calls
    between them)."""
    hand, inter = loop.handoff, loop.inter
    if hand is None:
        raise ValueError("the hand-off loop needs the episode's HandoffClient (zenoh_clients(..., handoff=True))")
    if inter is None or pool is None:
        raise ValueError("the hand-off loop runs the intervention methods (with a matcher pool)")
    z = loop.policy.encode(*_stack(history))  # (To, D): the first chunk's z and verdict by queries
    info = loop.verdict(obs.step, z[-1])
    while not obs.done:
        n = configured_execute(loop.config, intervened=info.ood)
        chain = Handoff(f"{loop.episode_id}-{obs.step}", loop.episode_id, inter.task, hand.id, list(ROUTE), obs.step,
                        seed=noise_seed(obs.step), n_execute=n or 0, source=loop.method.name, history=len(history),
                        z=z, current_proprio=loop.config.current_proprio)
        match_ms = between_ms = 0.0
        if info.ood:
            worker = pool.choose()
            if worker is None:
                raise ServiceError("no matcher worker is live", "unavailable")
            chain = dataclasses.replace(chain, route=["match", *ROUTE], matcher=worker,
                                        match=inter.request(obs, z[-1], inter.first_text()),
                                        stop_above_entropy=inter.stop_above_entropy())
        result = hand.run(chain)
        if info.ood:
            assert result.match_reply is not None
            match_ms = result.service_us.get("match", 0) / 1e3
            first = inter.matched(result.match_reply, match_ms)
            t1 = time.perf_counter()
            reply, asked = inter.refine(obs, z[-1], first)  # no call unless the chain stopped for it
            if result.stopped:  # the rest of the chain, from act, on the final match's ẑ
                assert reply.z_hat is not None
                result = hand.run(dataclasses.replace(
                    result, chain_id=f"{chain.chain_id}-r", route=result.route, z=_z_in(loop, reply.z_hat, z),
                    match=None, matcher="", stopped="", stop_above_entropy=None, service_us={}))
            between_ms = (time.perf_counter() - t1) * 1e3
            loop.rec.interventions += 1
            info.match, info.description, info.asked = reply, inter.description, asked
        latencies.append(match_ms + between_ms + result.service_us.get("act", 0) / 1e3)
        if on_chunk is not None:
            on_chunk(info)
        assert result.chunk is not None
        got = loop.sim.collect(obs.step, result.chunk.n_execute)
        for o in got:
            history.append(o)
            if on_obs is not None:
                on_obs(o)
        obs = got[-1]
        if obs.done or result.done:
            break
        assert result.z is not None and result.verdict is not None
        z, info = result.z, loop.count(result.verdict)
    return obs

