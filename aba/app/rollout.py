"""The closed control loop: episodes run through the real services over Zenoh.

Per chunk the controller stacks the last ``obs_horizon`` observations (the first one repeated at
the start of an episode, as in training), gets a plan, sends the plan's executable rows to the sim
as an ActionChunk and waits for their observations, until the sim says the episode is done. The
controller is light: no model, no physics and no matching run in it.

``method`` selects the loop (the paper's Sec. 4 and its baselines):

* ``vanilla`` — the policy with no intervention (the detector's verdicts are still recorded).
* ``aba`` — per chunk: z = E(o) (policy ``encode``), OOD verdict (detector). Nominal: act on z.
  OOD: match with the description l in force (matcher pool); when there is no l yet, or while the
  mode entropy of the retrieved set is above ``entropy_threshold``, ask the expert for a (refined)
  l and match again (at most ``max_refinements`` times per step; an answer that does not parse is
  sent back with the error, at most ``max_reasks`` times); then act on ẑ, the mean embedding
  history of the top-M retrieved ID observations (``act_from_embeddings``). l persists across
  steps and may be refined later in the episode. A chunk acted on ẑ executes
  ``execute_intervened`` actions (default 4 of the policy's Ta = 8) before the next detect/match:
  ẑ stands in for an observation the policy never saw, so the plan is re-grounded twice as often
  (on object-in-cup tuning seeds this turned most ABA grasp misses into grasps; Vanilla, which
  never acts on ẑ, executes Ta as trained — it was worse with 4; records: ``docs/results/tuning/``).
* ``policy-embed`` / ``dino-embed`` — the same intervention on OOD steps, with retrieval by cosine
  similarity of the policy embedding / of frozen foundation-model features, and no expert.

ẑ is the mean of the retrieved E(o) *whole*, as in the paper: the policy's embedding is [camera
features…, normalised proprioception (10)], and the retrieved rows' proprioception comes along
with their images. ``AbaConfig.current_proprio=True`` splices in the robot's current
proprioception instead; on hard object-in-cup placements that made grasps miss (the averaged
images and the current pose disagree), so it is off by default (README, "The ABA loop").
"""

from __future__ import annotations

import logging
import time
import uuid
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import zenoh

from aba.runtime.clients import (
    DetectorClient,
    ExpertClient,
    MatcherPool,
    PolicyClient,
    ServiceError,
    SimClient,
)
from aba_proto import ActionChunk, FeedbackRequest, Keys, MatchReply, MatchRequest, Observation
from aba_proto.spaces import PROPRIO_DIM

log = logging.getLogger(__name__)
METHODS = ("vanilla", "aba", "policy-embed", "dino-embed")
INTERVENTIONS = ("aba", "policy-embed", "dino-embed")
IdFrameFn = Callable[[int, int], np.ndarray]  # (trajectory id, step) → (H, W, 3) uint8 ID frame
# observation → the object labels a person watching the scene sees (the simulator's segmentation)
SceneLabelFn = Callable[[Observation], list[str]]


@dataclass(frozen=True)
class AbaConfig:
    """Knobs of the intervention loop (defaults are the ones the reported results use)."""

    top_m: int = 5
    entropy_threshold: float = 0.6  # nats; with n_c = 2 modes the maximum is ln 2 ≈ 0.69 (a 3/2 split of M=5 ≈ 0.67)
    max_refinements: int = 1  # expert refinements per OOD step, after the first description
    max_reasks: int = 2  # re-asks after an answer that does not parse, per question
    backend: str = "sim"  # segmentation of the OOD side: sim | cv
    current_proprio: bool = False  # True: ẑ's proprioception part = the current one (see module docstring)
    shadow_aba: bool = False  # baselines: also compute ABA's retrieval at each OOD step (retrieval analysis)
    execute: int | None = None  # every method: actions executed per plan, ≤ the policy's Ta (None: Ta)
    execute_intervened: int | None = 4  # on chunks acted on ẑ (OOD, interventions): replan after this many

    def __post_init__(self) -> None:
        for name in ("execute", "execute_intervened"):
            n = getattr(self, name)
            if n is not None and n < 1:
                raise ValueError(f"{name} must be >= 1 (actions per plan), got {n}")


@dataclass
class EpisodeRecord:
    """One rollout's outcome (the ``episodes`` rows of ``aba rollout --json``)."""

    task: str
    condition: str
    method: str
    seed: int
    subgoals: dict[str, bool]
    subgoal_names: dict[str, str]
    success: bool
    steps: int
    feedback_requests: int = 0
    wall_s: float = 0.0
    policy_ms_p50: float = 0.0
    reason: str = ""
    chunks: int = 0
    ood_chunks: int = 0  # chunks the detector flagged OOD
    interventions: int = 0  # chunks acted on a retrieved ẑ
    expert_timeouts: int = 0
    parse_errors: int = 0  # expert answers that did not parse (each was sent back with the error)
    matcher_retries: int = 0  # requests re-sent to another matcher worker
    relaxed_matches: int = 0  # matches where nothing was within λ_q
    detector_errors: int = 0  # vanilla: chunks without an OOD verdict (no bank for the checkpoint)
    match_ms_p50: float = 0.0
    descriptions: list[dict[str, Any]] = field(default_factory=list)  # {step, reason, text, timed_out, error}
    retrievals: list[dict[str, Any]] = field(default_factory=list)  # per OOD chunk: {step, traj (top-M), aba (shadow)}
    ood_scores: list[float] = field(default_factory=list)  # the detector's score per chunk (threshold: ood_threshold)
    ood_threshold: float = float("nan")
    backend: str = ""

    def to_json(self) -> dict:
        return asdict(self)


@dataclass
class Summary:
    episodes: int
    success_rate: float
    subgoal_rates: dict[str, float] = field(default_factory=dict)
    mean_steps: float = 0.0
    mean_feedback_requests: float = 0.0
    feedback_per_step: float = 0.0  # Σ feedback requests / Σ control steps
    ood_chunk_rate: float = 0.0


def summarise(records: list[EpisodeRecord]) -> Summary:
    if not records:
        return Summary(0, 0.0)
    names = sorted({k for r in records for k in r.subgoals})
    steps = sum(r.steps for r in records)
    chunks = sum(r.chunks for r in records)
    return Summary(
        episodes=len(records),
        success_rate=float(np.mean([r.success for r in records])),
        subgoal_rates={k: float(np.mean([r.subgoals.get(k, False) for r in records])) for k in names},
        mean_steps=float(np.mean([r.steps for r in records])),
        mean_feedback_requests=float(np.mean([r.feedback_requests for r in records])),
        feedback_per_step=float(sum(r.feedback_requests for r in records) / max(1, steps)),
        ood_chunk_rate=float(sum(r.ood_chunks for r in records) / max(1, chunks)),
    )


def _stack(history: deque[Observation]) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """History of To observations → images {cam: (To, H, W, 3)}, proprio (To, 10)."""
    cams = history[-1].images.keys()
    return ({c: np.stack([o.images[c] for o in history]) for c in cams},
            np.stack([o.proprio for o in history]).astype(np.float32))


@dataclass
class ChunkInfo:
    """What the loop decided for one chunk (for videos and monitors)."""

    step: int
    ood: bool
    score: float
    threshold: float
    description: str = ""
    asked: bool = False
    match: MatchReply | None = None


class _Intervention:
    """Per-episode state of an intervention method: the description l and the counters."""

    def __init__(self, session: zenoh.Session, keys: Keys, task: str, method: str, episode_id: str,
                 config: AbaConfig, pool: MatcherPool, expert: ExpertClient | None, rec: EpisodeRecord,
                 id_frames: IdFrameFn | None = None, scene_labels: SceneLabelFn | None = None) -> None:
        self.keys, self.task, self.method, self.episode_id = keys, task, method, episode_id
        self.config, self.pool, self.expert, self.rec = config, pool, expert, rec
        self.id_frames = id_frames
        self.scene_labels = scene_labels
        self.description = ""
        self._n = 0
        self.match_ms: list[float] = []
        self.retries0 = pool.retries

    def _match(self, obs: Observation, z: np.ndarray, text: str, method: str | None = None) -> MatchReply:
        self._n += 1
        method = method or self.method
        req = MatchRequest(f"{self.episode_id}-{self._n}", self.episode_id, obs.step, self.task, text or "pass",
                           proprio=np.asarray(obs.proprio, np.float32), images=obs.images,
                           segmentation=obs.segmentation if self.config.backend == "sim" else None,
                           top_m=self.config.top_m, backend=self.config.backend, method=method,
                           z=np.asarray(z, np.float32) if method == "policy-embed" else None)
        t0 = time.perf_counter()
        reply = self.pool.match(req)
        self.match_ms.append((time.perf_counter() - t0) * 1e3)
        if reply.relaxed:
            self.rec.relaxed_matches += 1
        return reply

    def _candidate_images(self, reply: MatchReply) -> list[np.ndarray]:
        """The top-M retrieved ID frames for the expert to look at (none without ``id_frames``, or
        when they cannot be drawn: the question goes out without them, logged once)."""
        if self.id_frames is None:
            return []
        try:
            return [np.ascontiguousarray(self.id_frames(int(t), int(s)), dtype=np.uint8)
                    for t, s in zip(reply.traj_ids[: reply.top_m], reply.steps[: reply.top_m], strict=True)]
        except Exception as exc:  # only the pictures are lost
            log.warning("%s: no ID frames for the expert (%s: %s)", self.task, type(exc).__name__, exc)
            self.id_frames = None
            return []

    def _labels_for_expert(self, obs: Observation, reply: MatchReply) -> list[str]:
        """What the expert is told is in view. The expert stands for a person watching the scene,
        who sees the objects as they are: with ``scene_labels`` (in simulation), the simulator's
        segmentation names them, whichever backend the matcher segments with; without it, the
        labels the matcher segmented (``MatchReply.labels``). With the ``cv`` backend those are
        the robot's own guesses from RGB, and an expert told a pen is a jenga block would answer
        about the wrong object."""
        if self.scene_labels is not None and obs.segmentation:
            return self.scene_labels(obs)
        return list(reply.labels)

    def _ask(self, obs: Observation, reason: str, reply: MatchReply, z: np.ndarray) -> MatchReply:
        """One question to the expert (re-asked with the error while the answer does not parse);
        adopts the answer as l when it parses. Returns the match under the l in force."""
        assert self.expert is not None
        error = ""
        candidates = self._candidate_images(reply)  # the same retrieval for every re-ask
        for _ in range(self.config.max_reasks + 1):
            self._n += 1
            req = FeedbackRequest(f"{self.episode_id}-q{self._n}", self.episode_id, obs.step, self.task, reason,
                                  description=self.description, entropy=float(reply.entropy), images=obs.images,
                                  candidate_images=candidates,
                                  candidate_modes=reply.mode_labels[: reply.top_m].astype(np.int32), error=error,
                                  labels=self._labels_for_expert(obs, reply))
            answer = self.expert.ask(req)
            self.rec.feedback_requests += 1
            self.rec.expert_timeouts += int(answer.timed_out)
            entry = {"step": obs.step, "reason": reason, "text": answer.text, "timed_out": answer.timed_out, "error": ""}
            self.rec.descriptions.append(entry)
            try:
                new = self._match(obs, z, answer.text)
            except ServiceError as exc:
                if exc.code != "bad-description":
                    raise
                self.rec.parse_errors += 1
                error = str(exc)
                entry["error"] = error.splitlines()[0]
                reason = "unparseable"
                continue
            self.description = answer.text if answer.text != "pass" or not self.description else self.description
            return new
        log.warning("%s step %d: no parseable answer after %d tries; keeping %r", self.episode_id, obs.step,
                    self.config.max_reasks + 1, self.description or "pass")
        return reply

    def _shadow(self, obs: Observation, z: np.ndarray, reply: MatchReply) -> list[int]:
        """ABA's top-M for this observation, with the expert's description (asked once per episode,
        not counted as feedback: the baseline itself never asks)."""
        if self.expert is None:
            return []
        if not self.description:
            first = self._match(obs, z, "pass", method="aba")
            answer = self.expert.ask(FeedbackRequest(f"{self.episode_id}-s{self._n}", self.episode_id, obs.step,
                                                     self.task, "shadow", labels=self._labels_for_expert(obs, first)))
            self.description = answer.text or "pass"
        try:
            aba = self._match(obs, z, self.description, method="aba")
        except ServiceError:
            return []
        return aba.traj_ids[: aba.top_m].tolist()

    def retrieve(self, obs: Observation, z: np.ndarray) -> tuple[MatchReply, bool]:
        """The retrieval of one OOD step → (final match, whether the expert was asked)."""
        reply = self._match(obs, z, self.description if self.method == "aba" else "pass")
        if self.method != "aba" or self.expert is None:
            top = reply.traj_ids[: reply.top_m].tolist()
            shadow = self._shadow(obs, z, reply) if self.config.shadow_aba else []
            self.rec.retrievals.append({"step": obs.step, "traj": top, "aba": shadow})
            return reply, False
        asked = False
        if not self.description:
            reply, asked = self._ask(obs, "no-description", reply, z), True
        for _ in range(self.config.max_refinements):
            if not reply.entropy > self.config.entropy_threshold:
                break
            before = self.description
            reply, asked = self._ask(obs, "high-entropy", reply, z), True
            if self.description == before:  # the expert has nothing to add
                break
        self.rec.retrievals.append({"step": obs.step, "traj": reply.traj_ids[: reply.top_m].tolist(), "aba": []})
        return reply, asked

    def finish(self) -> None:
        self.rec.matcher_retries = self.pool.retries - self.retries0
        self.rec.match_ms_p50 = float(np.median(self.match_ms)) if self.match_ms else 0.0


def _executed(ta: int, config: AbaConfig, intervened: bool) -> int:
    """Actions of a plan to execute: ``execute_intervened`` on a chunk acted on ẑ, else ``execute``;
    never more than the policy's Ta."""
    n = config.execute_intervened if intervened and config.execute_intervened is not None else config.execute
    return ta if n is None else min(n, ta)


def run_episode(session: zenoh.Session, keys: Keys, task: str, condition: str, seed: int, method: str = "vanilla",
                obs_horizon: int = 2, on_obs: Callable[[Observation], None] | None = None,
                timeout: float = 60.0, config: AbaConfig | None = None, pool: MatcherPool | None = None,
                on_chunk: Callable[[ChunkInfo], None] | None = None, use_expert: bool = True,
                id_frames: IdFrameFn | None = None, scene_labels: SceneLabelFn | None = None) -> EpisodeRecord:
    """Run one episode to its end; ``on_obs`` sees every observation (e.g. to record a video),
    ``on_chunk`` every chunk's decision. ``pool``: a shared :class:`MatcherPool` (made here when
    absent and the method intervenes). ``id_frames(traj, step)`` → (H, W, 3) uint8 draws a
    retrieved ID frame (``aba.app.video.IdFrames.frame``): with it, every question to the expert
    carries the top-M retrieved frames (``FeedbackRequest.candidate_images``).
    ``scene_labels(obs)``: the labels the expert is told are in view (see
    ``_Intervention._labels_for_expert``); without it, the matcher's."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose from {list(METHODS)}")
    config = config or AbaConfig()
    sim = SimClient(session, keys, timeout=timeout)
    policy = PolicyClient(session, keys, task, timeout=timeout)
    detector = DetectorClient(session, keys, task, timeout=timeout)
    own_pool = pool is None and method in INTERVENTIONS
    if own_pool:
        pool = MatcherPool(session, keys)
        pool.wait_for(1, timeout=timeout)
    episode_id = f"{task}-{condition}-{seed}-{uuid.uuid4().hex[:6]}"
    rec = EpisodeRecord(task=task, condition=condition, method=method, seed=seed, subgoals={}, subgoal_names={},
                        success=False, steps=0, backend=config.backend if method == "aba" else "")
    inter = None
    if method in INTERVENTIONS:
        assert pool is not None
        wants_expert = use_expert and (method == "aba" or config.shadow_aba)
        inter = _Intervention(session, keys, task, method, episode_id, config, pool,
                              ExpertClient(session, keys) if wants_expert else None, rec, id_frames, scene_labels)
    t0 = time.monotonic()
    latencies: list[float] = []
    obs: Observation | None = None
    try:
        obs = sim.reset(episode_id, task, condition, seed)
        if on_obs is not None:
            on_obs(obs)
        history: deque[Observation] = deque([obs] * obs_horizon, maxlen=obs_horizon)
        while not obs.done:
            images, proprio = _stack(history)
            t1 = time.perf_counter()
            noise_seed = seed * 100_003 + obs.step
            if inter is None:
                plan = policy.act(images, proprio, seed=noise_seed)
                z_now = np.asarray(plan.z)[0, -1]
            else:
                z_hist = policy.encode(images, proprio)  # (To, D)
                z_now = z_hist[-1]
            try:
                verdict = detector.score(episode_id, obs.step, z_now)
                info = ChunkInfo(obs.step, verdict.is_ood, verdict.score, verdict.threshold)
            except ServiceError as exc:
                if inter is not None:  # the interventions need the verdict
                    raise
                rec.detector_errors += 1  # vanilla only records it
                if rec.detector_errors == 1:
                    log.warning("no OOD verdicts for %s (vanilla goes on without them): %s", episode_id, exc)
                info = ChunkInfo(obs.step, False, float("nan"), float("nan"))
            rec.chunks += 1
            rec.ood_chunks += int(info.ood)
            rec.ood_scores.append(round(float(info.score), 5))
            rec.ood_threshold = float(info.threshold)
            if inter is not None:
                z_in = z_hist
                if verdict.is_ood:
                    reply, info.asked = inter.retrieve(obs, z_now)
                    z_in = np.asarray(reply.z_hat, np.float32).copy()
                    if config.current_proprio:
                        z_in[:, -PROPRIO_DIM:] = z_hist[:, -PROPRIO_DIM:]
                    rec.interventions += 1
                    info.match, info.description = reply, inter.description
                plan = policy.act_from_embeddings(z_in[None], seed=noise_seed)
            latencies.append((time.perf_counter() - t1) * 1e3)
            if on_chunk is not None:
                on_chunk(info)
            n_exec = _executed(plan.execute_len, config, intervened=inter is not None and info.ood)
            rows = plan.actions[0, plan.execute_start: plan.execute_start + n_exec]
            got = sim.execute(ActionChunk(episode_id, obs.step, actions=rows, n_execute=len(rows), source=method))
            for o in got:
                history.append(o)
                if on_obs is not None:
                    on_obs(o)
            obs = got[-1]
        summary = sim.summary()
    except ServiceError as exc:  # the episode is recorded as failed, with the reason, and the run goes on
        log.error("episode %s (seed %d) failed: %s", episode_id, seed, exc)
        rec.steps = obs.step if obs is not None else 0
        rec.wall_s, rec.reason = time.monotonic() - t0, f"error: {exc}"
        return rec
    finally:
        if inter is not None:
            inter.finish()
        if own_pool and pool is not None:
            pool.close()
        sim.close()
    # the paper's letters, in the task's sub-goal order (sweep: A aligned, B swept; cup: A grasped, B mode, C in_mug)
    rec.subgoals = {chr(ord("A") + i): bool(v) for i, v in enumerate(summary.subgoals.values())}
    rec.subgoal_names = {chr(ord("A") + i): k for i, k in enumerate(summary.subgoals)}
    rec.success, rec.steps, rec.reason = summary.success, summary.steps, summary.reason
    rec.wall_s = time.monotonic() - t0
    rec.policy_ms_p50 = float(np.median(latencies)) if latencies else 0.0
    return rec
