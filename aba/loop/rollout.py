"""The closed control loop: episodes run through the real services over Zenoh.

Per chunk the controller stacks the last ``obs_horizon`` observations (the first one repeated at
the start of an episode, as in training), gets a plan, sends the plan's executable rows to the sim
as an ActionChunk and waits for their observations, until the sim says the episode is done. The
controller is light: no model, no physics and no matching run in it.

``method`` (a name of :mod:`aba_domain.methods`) selects the loop (the paper's Sec. 4 and its baselines):

* ``vanilla`` — the policy with no intervention (the detector's verdicts are still recorded).
* ``aba`` (``aba-cv``: the OOD side segmented from RGB alone) — per chunk: z = E(o) (policy
  ``encode``) and the OOD verdict (detector). Nominal: act on z. OOD: retrieve with the
  description l in force (:class:`~aba.loop.intervention.Intervention`: the matcher pool, and the
  expert when there is no l yet or the retrieved set's modes disagree), then act on ẑ, the mean
  embedding history of the top-M retrieved ID observations (``act_from_embeddings``). A chunk
  acted on ẑ executes ``execute_intervened`` actions before the next verdict: ẑ stands in for an
  observation the policy never saw, so its plan is re-grounded sooner (the settings:
  :class:`~aba.loop.episode.AbaConfig`).
* ``policy-embed`` / ``dino-embed`` — the same intervention on OOD steps, with retrieval by cosine
  similarity of the policy embedding / of frozen image features, and no expert.

ẑ is the mean of the retrieved E(o) *whole*, as in the paper: the policy's embedding is [camera
features…, normalised proprioception (10)], and the retrieved rows' proprioception comes along
with their images (``AbaConfig.current_proprio`` splices in the robot's own instead).

Recovery: the queries that are safe to repeat (encode, act, act_from_embeddings, score, match,
the expert's question, the sim's reset) are retried on a restarted or another instance within
the :class:`~aba_runtime.retry.RetryPolicy`'s deadline, so the episode in progress goes on; the
record counts the retries per query (``retries``) and the seconds spent recovering
(``recovery_s``). The action chunks are never re-sent (the sim executes a chunk only at its
``start_step``), so no control step is lost or executed twice. A sim that dies ends the episode
with the reason ``error: sim lost: …``; the next episode's reset waits for it to be back.
Vanilla, which only records the detector's verdicts, does not retry the detector.
"""

from __future__ import annotations

import logging
import time
import uuid
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import zenoh

from aba.loop.episode import AbaConfig, ChunkInfo, EpisodeRecord
from aba.loop.intervention import IdFrameFn, Intervention
from aba_domain import methods
from aba_domain.methods import Method
from aba_domain.seeds import split_of
from aba_proto import ActionChunk, ActReply, EpisodeSummary, Keys, Observation, OODVerdict
from aba_proto.spaces import embedding_to_act
from aba_runtime.clients import (
    DetectorClient,
    ExpertClient,
    PolicyClient,
    ServiceError,
    SimClient,
    SimLost,
)
from aba_runtime.pool import MatcherPool
from aba_runtime.retry import Retrier, RetryPolicy
from aba_runtime.transport import LINK_LOST, link_lost

log = logging.getLogger(__name__)


def _stack(history: deque[Observation]) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """History of To observations → images {cam: (To, H, W, 3)}, proprio (To, 10)."""
    cams = history[-1].images.keys()
    return ({c: np.stack([o.images[c] for o in history]) for c in cams},
            np.stack([o.proprio for o in history]).astype(np.float32))


def configured_execute(config: AbaConfig, intervened: bool) -> int | None:
    """Actions of a plan to execute as configured: ``execute_intervened`` on a chunk acted on ẑ,
    else ``execute``; None: the policy's Ta."""
    return config.execute_intervened if intervened and config.execute_intervened is not None else config.execute


def actions_to_execute(ta: int, config: AbaConfig, intervened: bool) -> int:
    """Actions of a plan to execute (:func:`configured_execute`), never more than the policy's Ta."""
    n = configured_execute(config, intervened)
    return ta if n is None else min(n, ta)


@dataclass
class EpisodeClients:
    """What one episode talks to: the sim, the policy, the detector and (when the method asks
    one) the expert. :func:`zenoh_clients` makes the real ones; ``aba bench stack``'s in-process
    twin passes objects with the same methods that call the services' code directly."""

    sim: SimClient
    policy: PolicyClient
    detector: DetectorClient
    expert: ExpertClient | None


#: makes an episode's clients: (task, whether the method intervenes, whether it asks the expert)
ClientFactory = Callable[[str, bool, bool], EpisodeClients]


def zenoh_clients(session: zenoh.Session, keys: Keys, timeout: float, retrier: Retrier) -> ClientFactory:
    """The factory of the Zenoh clients of one episode (the default of :func:`open_chunks`)."""

    def make(task: str, intervenes: bool, wants_expert: bool) -> EpisodeClients:
        return EpisodeClients(
            sim=SimClient(session, keys, timeout=timeout, retrier=retrier),
            policy=PolicyClient(session, keys, task, timeout=timeout, retrier=retrier),
            # vanilla goes on without verdicts: it does not wait for a detector to come back
            detector=DetectorClient(session, keys, task, timeout=timeout, retrier=retrier if intervenes else None),
            expert=ExpertClient(session, keys, retrier=retrier) if wants_expert else None)

    return make


class _Chunks:
    """One episode's clients and per-chunk steps: the verdict on z, the plan, its execution."""

    def __init__(self, clients: EpisodeClients, method: Method, episode_id: str, config: AbaConfig,
                 rec: EpisodeRecord, inter: Intervention | None) -> None:
        self.sim, self.policy, self.detector = clients.sim, clients.policy, clients.detector
        self.method, self.episode_id, self.config, self.rec, self.inter = method, episode_id, config, rec, inter

    def verdict(self, step: int, z_now: np.ndarray) -> ChunkInfo:
        """The detector's verdict on z, counted in the record. Vanilla goes on without one (it
        only records verdicts); the interventions need it, so its failure ends their episode."""
        try:
            v = self.detector.score(self.episode_id, step, z_now)
        except ServiceError as exc:
            if self.inter is not None:
                raise
            self.rec.detector_errors += 1
            if self.rec.detector_errors == 1:
                log.warning("no OOD verdicts for %s (vanilla goes on without them): %s", self.episode_id, exc)
            return self._count(ChunkInfo(step, False, float("nan"), float("nan")))
        return self.count(v)

    def count(self, v: OODVerdict) -> ChunkInfo:
        """A verdict's chunk, counted in the record."""
        return self._count(ChunkInfo(v.step, v.is_ood, v.score, v.threshold))

    def _count(self, info: ChunkInfo) -> ChunkInfo:
        self.rec.chunks += 1
        self.rec.ood_chunks += int(info.ood)
        self.rec.ood_scores.append(round(float(info.score), 5))
        self.rec.ood_threshold = float(info.threshold)
        return info

    def plan(self, obs: Observation, history: deque[Observation], noise_seed: int) -> tuple[ActReply, ChunkInfo]:
        """Encode, detect and act for the chunk starting at ``obs``: on z, or on ẑ when OOD."""
        images, proprio = _stack(history)
        if self.inter is None:
            plan = self.policy.act(images, proprio, seed=noise_seed)
            return plan, self.verdict(obs.step, np.asarray(plan.z)[0, -1])
        z_hist = self.policy.encode(images, proprio)  # (To, D)
        info = self.verdict(obs.step, z_hist[-1])
        z_in = z_hist
        if info.ood:
            reply, info.asked = self.inter.retrieve(obs, z_hist[-1])
            z_in = embedding_to_act(reply.z_hat, z_hist, self.config.current_proprio)
            self.rec.interventions += 1
            info.match, info.description = reply, self.inter.description
        return self.policy.act_from_embeddings(z_in[None], seed=noise_seed), info

    def execute(self, obs: Observation, plan: ActReply, info: ChunkInfo) -> list[Observation]:
        """Send the plan's executable rows to the sim; its observations, one per control step."""
        n_exec = actions_to_execute(plan.execute_len, self.config, intervened=self.inter is not None and info.ood)
        rows = plan.actions[0, plan.execute_start: plan.execute_start + n_exec]
        return self.sim.execute(ActionChunk(self.episode_id, obs.step, actions=rows, n_execute=len(rows),
                                            source=self.method.name))


def open_chunks(session: zenoh.Session | None, keys: Keys, task: str, condition: str, seed: int, method: Method,
                config: AbaConfig, pool: MatcherPool | None, timeout: float, retrier: Retrier, use_expert: bool = True,
                id_frames: IdFrameFn | None = None, name_scene: bool = False,
                label_names: Sequence[str] = (), clients: ClientFactory | None = None) -> _Chunks:
    """One episode's clients, record (``.rec``) and intervention (``.inter``, None for vanilla),
    under a fresh episode id ``<task>-<condition>-<seed>-<hex>``: what :func:`run_episode` drives,
    and what a load generator plans chunks with (``aba lab chaos``). ``clients``: who makes the
    episode's clients (default: :func:`zenoh_clients` on ``session``)."""
    episode_id = f"{task}-{condition}-{seed}-{uuid.uuid4().hex[:6]}"
    rec = EpisodeRecord(task=task, condition=condition, method=method.family, seed=seed, subgoals={},
                        subgoal_names={}, success=False, steps=0, backend=method.backend if method.is_aba else "",
                        split=split_of(seed))
    if clients is None:
        assert session is not None, "open_chunks needs a session or a client factory"
        clients = zenoh_clients(session, keys, timeout, retrier)
    wants_expert = method.intervenes and use_expert and (method.asks_expert or method.records_aba_set)
    made = clients(task, method.intervenes, wants_expert)
    inter = None
    if method.intervenes:
        assert pool is not None
        inter = Intervention(task, method, episode_id, config, pool, made.expert, rec, id_frames, name_scene,
                             label_names)
    return _Chunks(made, method, episode_id, config, rec, inter)


def run_episode(session: zenoh.Session | None, keys: Keys, task: str, condition: str, seed: int,
                method: str = "vanilla", obs_horizon: int = 2, on_obs: Callable[[Observation], None] | None = None,
                timeout: float = 60.0, config: AbaConfig | None = None, pool: MatcherPool | None = None,
                on_chunk: Callable[[ChunkInfo], None] | None = None, use_expert: bool = True,
                id_frames: IdFrameFn | None = None, name_scene: bool = False,
                retry: RetryPolicy | None = None, label_names: Sequence[str] = (),
                clients: ClientFactory | None = None) -> EpisodeRecord:
    """Run one episode of ``method`` (a name of :mod:`aba_domain.methods`) to its end.

    ``on_obs`` sees every observation (e.g. to record a video), ``on_chunk`` every chunk's
    decision. ``pool``: a shared :class:`MatcherPool` (made here when absent and the method
    intervenes). ``id_frames(traj, step, mode)`` → (H, W, 3) uint8 draws a retrieved ID frame
    (``aba.video.IdFrames.frame``): with it, every question to the expert carries the top-M
    retrieved frames. ``name_scene``: the expert is told the objects in view by the simulator's
    segmentation (see :meth:`Intervention.labels_for_expert`); without it, the matcher's labels.
    The segmentation's label table (id i → name) is the sim's own, from the episode's first
    observation (``label_names`` where that has none); with it, questions carry the
    segmentation. ``retry``: how long the queries safe to repeat are retried (default
    :class:`RetryPolicy`; ``timeout`` is per attempt, s).
    ``clients``: see :func:`open_chunks` (``session`` may then be None, with ``pool`` given)."""
    m = methods.get(method)
    config = config or AbaConfig()
    retrier = Retrier(retry)
    own_pool = pool is None and m.intervenes
    if own_pool:
        assert session is not None, "run_episode needs a session to make a matcher pool"
        pool = MatcherPool(session, keys, retry=retrier.policy)
        pool.wait_for(1, timeout=timeout)
    loop = open_chunks(session, keys, task, condition, seed, m, config, pool, timeout, retrier, use_expert,
                       id_frames, name_scene, label_names, clients)
    rec, inter = loop.rec, loop.inter
    episode_id = loop.episode_id
    t0 = time.monotonic()
    latencies: list[float] = []
    obs: Observation | None = None
    try:
        obs = loop.sim.reset(episode_id, task, condition, seed)
        if inter is not None and obs.label_names:  # the sim's table: the one its segmentation is in
            inter.label_names = list(obs.label_names)
        if on_obs is not None:
            on_obs(obs)
        history: deque[Observation] = deque([obs] * obs_horizon, maxlen=obs_horizon)
        while not obs.done:
            t1 = time.perf_counter()
            plan, info = loop.plan(obs, history, noise_seed=seed * 100_003 + obs.step)
            latencies.append((time.perf_counter() - t1) * 1e3)
            if on_chunk is not None:
                on_chunk(info)
            got = loop.execute(obs, plan, info)
            for o in got:
                history.append(o)
                if on_obs is not None:
                    on_obs(o)
            obs = got[-1]
        summary = loop.sim.summary()
    except ServiceError as exc:  # the episode is recorded as failed, with the reason, and the run goes on
        if obs is None and exc.code == "unknown-name":
            raise  # the sim refused the reset's task or condition: the caller's input, not a failure to record
        log.error("episode %s (seed %d) failed: %s", episode_id, seed, exc)
        rec.steps = obs.step if obs is not None else 0
        why = str(exc)
        if session is not None and LINK_LOST not in why and link_lost(session):  # not the service's fault: this process's link
            why = f"{LINK_LOST}: {why}"
        rec.wall_s, rec.reason = time.monotonic() - t0, f"error: {why}"
        if isinstance(exc, SimLost):
            rec.sim_lost = True
        return rec
    finally:
        if inter is not None:
            inter.finish()
        rec.retries = {**retrier.snapshot(), **({"matcher/match": rec.matcher_retries} if rec.matcher_retries else {})}
        rec.recovery_s = round(retrier.recovery_s + (inter.recovery_s if inter is not None else 0.0), 3)
        if own_pool and pool is not None:
            pool.close()
        loop.sim.close()
    _finish(rec, summary, time.monotonic() - t0, latencies)
    return rec


def _finish(rec: EpisodeRecord, summary: EpisodeSummary, wall_s: float, latencies: list[float]) -> None:
    """The sim's verdict into the record, sub-goals under the paper's letters in the task's
    order (sweep: A aligned, B swept; cup: A grasped, B mode, C in mug)."""
    rec.subgoals = {chr(ord("A") + i): bool(v) for i, v in enumerate(summary.subgoals.values())}
    rec.subgoal_names = {chr(ord("A") + i): k for i, k in enumerate(summary.subgoals)}
    rec.success, rec.steps, rec.reason = summary.success, summary.steps, summary.reason
    rec.wall_s = wall_s
    rec.policy_ms_p50 = float(np.median(latencies)) if latencies else 0.0
