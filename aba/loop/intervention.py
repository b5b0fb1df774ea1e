"""The intervention on OOD steps: retrieval through the matcher pool and, for ABA, the expert's
description l — asked when there is none yet, refined while the retrieved set's behaviour modes
disagree (mode entropy above ``AbaConfig.entropy_threshold``), re-asked with the parser's error
when an answer does not parse. The baselines retrieve without an expert and may record ABA's set
for the same observation (``Method.records_aba_set``).

The expert gateway may answer a ``no-description`` question from its correspondence memory
(``FeedbackReply.expert == "memory"``): nobody was asked, so the answer counts in
``memory_answers``, not in ``feedback_requests``. The robot's half of the memory is the rule
below it: while the mode entropy stays above the threshold the robot asks again (``high-entropy``),
and that question goes to the person."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from aba.loop.episode import AbaConfig, EpisodeRecord
from aba_domain.catalog import labels_in_view
from aba_domain.methods import Method
from aba_proto import FeedbackRequest, MatchReply, MatchRequest, Observation
from aba_runtime.clients import ExpertClient, ServiceError
from aba_runtime.pool import MatcherPool

log = logging.getLogger(__name__)
#: (trajectory id, step, behaviour mode) → (H, W, 3) uint8 ID frame, the mode shown by what it does
IdFrameFn = Callable[[int, int, int], np.ndarray]


class Intervention:
    """Per-episode state of an intervention method: the description l in force and the counters
    it adds to the episode's record."""

    def __init__(self, task: str, method: Method, episode_id: str, config: AbaConfig, pool: MatcherPool,
                 expert: ExpertClient | None, rec: EpisodeRecord, id_frames: IdFrameFn | None = None,
                 name_scene: bool = False, label_names: Sequence[str] = ()) -> None:
        if not method.intervenes:
            raise ValueError(f"{method.name} does not intervene")
        self.task, self.method, self.episode_id = task, method, episode_id
        self.backend = method.backend or "sim"  # the baselines' shadow ABA segments from the simulator
        self.config, self.pool, self.expert, self.rec = config, pool, expert, rec
        self.id_frames = id_frames
        self.name_scene = name_scene
        self.label_names = list(label_names)  # segmentation id i → label (the sim's table)
        self.description = ""
        self._n = 0
        self.match_ms: list[float] = []
        self.retries0, self.recovery0 = pool.retries, getattr(pool, "recovery_s", 0.0)
        self.recovery_s = 0.0  # the pool's seconds recovering during this episode (set by finish)

    def request(self, obs: Observation, z: np.ndarray, text: str, retrieval: str | None = None) -> MatchRequest:
        """The MatchRequest of one OOD step: ``obs``, its z (D,), the description ``text``."""
        self._n += 1
        retrieval = retrieval or self.method.retrieval
        return MatchRequest(f"{self.episode_id}-{self._n}", self.episode_id, obs.step, self.task, text or "pass",
                            proprio=np.asarray(obs.proprio, np.float32), images=obs.images,
                            segmentation=obs.segmentation if self.backend == "sim" else None,
                            top_m=self.config.top_m, backend=self.backend, method=retrieval,
                            z=np.asarray(z, np.float32) if retrieval == "policy-embed" else None)

    def first_text(self) -> str:
        """The description the first match of an OOD step is made with."""
        return self.description if self.method.asks_expert else "pass"

    def matched(self, reply: MatchReply, ms: float) -> MatchReply:
        """Count a match's reply (``ms``: how long it took) in the record."""
        self.match_ms.append(ms)
        if reply.relaxed:
            self.rec.relaxed_matches += 1
        return reply

    def _match(self, obs: Observation, z: np.ndarray, text: str, retrieval: str | None = None) -> MatchReply:
        req = self.request(obs, z, text, retrieval)
        t0 = time.perf_counter()
        reply = self.pool.match(req)
        return self.matched(reply, (time.perf_counter() - t0) * 1e3)

    def _candidate_images(self, reply: MatchReply) -> list[np.ndarray]:
        """The top-M retrieved ID frames for the expert to look at (none without ``id_frames``, or
        when they cannot be drawn: the question goes out without them, logged once)."""
        if self.id_frames is None:
            return []
        try:
            top = reply.top_m
            return [np.ascontiguousarray(self.id_frames(int(t), int(s), int(m)), dtype=np.uint8)
                    for t, s, m in zip(reply.traj_ids[:top], reply.steps[:top], reply.mode_labels[:top], strict=True)]
        except Exception as exc:  # only the pictures are lost
            log.warning("%s: no ID frames for the expert (%s: %s)", self.task, type(exc).__name__, exc)
            self.id_frames = None
            return []

    def labels_for_expert(self, obs: Observation, reply: MatchReply) -> list[str]:
        """What the expert is told is in view. The expert stands for a person watching the scene,
        who sees the objects as they are: with ``name_scene`` (in simulation), the simulator's
        segmentation names them with its label table, whichever backend the matcher segments
        with; without it, the labels the matcher segmented (``MatchReply.labels``). With the
        ``cv`` backend those are the robot's own guesses from RGB, and an expert told a pen is a
        jenga block would answer about the wrong object."""
        if self.name_scene and obs.segmentation and self.label_names:
            return labels_in_view(obs.segmentation, dict(enumerate(self.label_names)))
        return list(reply.labels)

    def _segments(self, obs: Observation) -> dict[str, Any]:
        """The simulator's segmentation and its label names for the expert (none without both)."""
        if not obs.segmentation or not self.label_names:
            return {}
        return {"segmentation": obs.segmentation, "label_names": self.label_names}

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
                                  candidate_modes=reply.mode_labels[: reply.top_m].astype(np.int32),
                                  candidate_ids=np.stack([reply.traj_ids, reply.steps], axis=1)[: len(candidates)]
                                  .astype(np.int32) if candidates else None, error=error,
                                  labels=self.labels_for_expert(obs, reply), **self._segments(obs))
            answer = self.expert.ask(req)
            if answer.expert == "memory":
                self.rec.memory_answers += 1
            else:
                self.rec.feedback_requests += 1
            self.rec.expert_timeouts += int(answer.timed_out)
            entry = {"step": obs.step, "reason": reason, "text": answer.text, "timed_out": answer.timed_out, "error": "",
                     "expert": answer.expert, "proposal": answer.proposal, **({"note": answer.note} if answer.note else {})}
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
            first = self._match(obs, z, "pass", retrieval="aba")
            answer = self.expert.ask(FeedbackRequest(f"{self.episode_id}-s{self._n}", self.episode_id, obs.step,
                                                     self.task, "shadow", labels=self.labels_for_expert(obs, first)))
            self.description = answer.text or "pass"
        try:
            aba = self._match(obs, z, self.description, retrieval="aba")
        except ServiceError:
            return []
        return aba.traj_ids[: aba.top_m].tolist()

    def retrieve(self, obs: Observation, z: np.ndarray) -> tuple[MatchReply, bool]:
        """The retrieval of one OOD step → (final match, whether the expert was asked)."""
        return self.refine(obs, z, self._match(obs, z, self.first_text()))

    def refine(self, obs: Observation, z: np.ndarray, reply: MatchReply) -> tuple[MatchReply, bool]:
        """An OOD step's retrieval after its first match ``reply`` (made with :meth:`first_text`):
        the shadow retrieval, or the expert's (refined) description and the matches it brings
        → (final match, whether the expert was asked)."""
        if not self.method.asks_expert or self.expert is None:
            top = reply.traj_ids[: reply.top_m].tolist()
            shadow = self._shadow(obs, z, reply) if self.method.records_aba_set else []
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
        self.recovery_s = getattr(self.pool, "recovery_s", 0.0) - self.recovery0
        self.rec.match_ms_p50 = float(np.median(self.match_ms)) if self.match_ms else 0.0
