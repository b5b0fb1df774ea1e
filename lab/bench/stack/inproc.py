"""The in-process twin of the system: the episode loop of :func:`aba.loop.rollout.run_episode`
with every service's public core called directly, in this process, with no Zenoh and no
serialisation: the sim's :class:`~services.sim.episodes.Episodes`, the policy's
:class:`~services.policy.runtime.PolicyRuntime`, the detector's :class:`~services.detector.scoring.Scoring`,
the matcher's :class:`~services.matcher.retrieval.Retrieval` and the expert gateway's
:class:`~services.expert.gateway.Gateway` with the oracle, each given the request messages the
Zenoh clients would send.

Numerics run on one thread, as in each service process (``single_threaded_numerics``; the policy
service's ``--threads`` default is 1), and rendering on the sim service's default render threads.
What differs from the distributed loop is the transport: encoding, the hops through the router,
decoding, and the services' queues.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from aba.loop.rollout import ClientFactory, EpisodeClients
from aba_proto import (
    ActReply,
    EncodeReply,
    EpisodeSummary,
    FeedbackReply,
    FeedbackRequest,
    Keys,
    MatchReply,
    MatchRequest,
    Message,
    Observation,
    OODVerdict,
    ResetRequest,
)
from aba_proto import Embedding as EmbeddingMsg
from aba_runtime.clients import DetectorClient, ExpertClient, PolicyClient, SimClient


class LocalSim(SimClient):
    """The sim's episodes in this process (the :class:`SimClient` interface)."""

    def __init__(self, image_size: int = 96) -> None:
        from services.sim.episodes import Episodes

        self.episodes = Episodes(image_size)
        self._summary: EpisodeSummary | None = None

    def reset(self, episode_id: str, task: str, condition: str, seed: int) -> Observation:
        self._summary = None
        first, _new = self.episodes.reset(ResetRequest(episode_id, task, condition, seed))
        return first

    def execute(self, chunk: Any) -> list[Observation]:
        out = []
        for msg, summary in self.episodes.run_chunk(chunk):
            out.append(msg)
            self._summary = summary or self._summary
        return out

    def summary(self, timeout: float = 5.0) -> EpisodeSummary:
        assert self._summary is not None, "the episode has not ended"
        return self._summary

    def close(self) -> None:  # the scenes are kept for the next episode (as the service caches them)
        pass

    def shutdown(self) -> None:
        self.episodes.close()


class LocalPolicy(PolicyClient):
    """The policy's core, given the requests :class:`PolicyClient` makes."""

    def __init__(self, runtime: Any, task: str) -> None:
        self.task, self.keys, self.retrier, self._n = task, Keys(), None, 0
        self._handlers = {self.keys.policy_encode: runtime.handle_encode, self.keys.policy_act: runtime.handle_act,
                          self.keys.policy_act_from_embeddings: runtime.handle_act_from_embeddings}

    def _query(self, what: str, key: str, req: Message, expect: type[Message]) -> Message:
        reply = self._handlers[key](req)
        assert isinstance(reply, EncodeReply | ActReply)
        return reply


class LocalDetector(DetectorClient):
    """The detector's core, asked directly."""

    def __init__(self, scoring: Any, task: str) -> None:
        self.scoring, self.task = scoring, task

    def score(self, episode_id: str, step: int, z: np.ndarray) -> OODVerdict:
        return self.scoring.handle_score(EmbeddingMsg(episode_id, step, z=np.asarray(z, np.float32).reshape(-1),
                                                      task=self.task))


class LocalPool:
    """The matcher worker's core in place of the :class:`~aba_runtime.pool.MatcherPool`."""

    def __init__(self, retrieval: Any) -> None:
        self.retrieval, self.retries, self.recovery_s = retrieval, 0, 0.0

    def match(self, request: MatchRequest) -> MatchReply:
        return self.retrieval.handle_match(request)


class LocalExpert(ExpertClient):
    """The expert gateway's core with the oracle it runs by default, asked directly."""

    def __init__(self) -> None:
        from services.expert.gateway import Gateway

        self.gateway = Gateway()

    def ask(self, request: FeedbackRequest) -> FeedbackReply:
        return self.gateway.answer(request)


class InProcessSystem:
    """Every service's core in this process; :meth:`clients` is a :data:`ClientFactory` for
    ``run_episode(None, ..., pool=system.pool, clients=system.clients)``."""

    def __init__(self, checkpoints: Path, preload: tuple[str, ...] = ()) -> None:
        from aba_runtime.process import single_threaded_numerics
        from services.detector.scoring import Scoring
        from services.matcher.retrieval import Retrieval
        from services.policy.runtime import PolicyRuntime
        from services.sim.sensors import set_render_threads
        from services.sim.service import DEFAULT_RENDER_THREADS

        single_threaded_numerics()
        set_render_threads(DEFAULT_RENDER_THREADS)  # as the sim service renders (before the first GL context)
        self.policy = PolicyRuntime(checkpoints)
        self.scoring = Scoring(checkpoints)
        self.retrieval = Retrieval("matcher-inproc", checkpoints, Path("data"))
        for task in preload:  # loaded now, as the services do at start, not on the first step
            self.policy.get(task)
            self.scoring.detector(task)
        self.retrieval.preload(preload)
        self.sim = LocalSim()
        self.pool = LocalPool(self.retrieval)
        self.expert = LocalExpert()

    @property
    def clients(self) -> ClientFactory:
        def make(task: str, intervenes: bool, wants_expert: bool) -> EpisodeClients:
            return EpisodeClients(sim=self.sim, policy=LocalPolicy(self.policy, task),
                                  detector=LocalDetector(self.scoring, task),
                                  expert=self.expert if wants_expert else None)

        return make

    def close(self) -> None:
        self.sim.shutdown()
