"""The in-process twin of the system: the episode loop of :func:`aba.app.rollout.run_episode`
with every service's own code called directly, in this process, with no Zenoh and no
serialisation.

- the sim: :class:`services.sim.env.AbaSimEnv` and :func:`services.sim.service.chunk_steps`,
  what the sim service runs;
- the policy, detector and matcher: their service classes constructed but never started (no
  session), their query handlers called with the request messages the Zenoh clients would send;
- the expert: the oracle backend the gateway runs by default.

Numerics run on one thread, as in each service process (``single_threaded_numerics``; the policy
service's ``--threads`` default is 1), and rendering on the sim service's default render threads. What differs from the distributed loop is the transport:
encoding, the hops through the router, decoding, and the services' queues.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from aba.runtime.clients import DetectorClient, ExpertClient, PolicyClient, SimClient
from aba.runtime.transport import TransportConfig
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

from ..rollout import ClientFactory, EpisodeClients

#: a session config that is never opened: the services below are constructed, not started
_UNUSED = TransportConfig()


class LocalSim(SimClient):
    """The sim's episodes in this process (the :class:`SimClient` interface)."""

    def __init__(self, image_size: int = 96) -> None:
        from aba.domain.catalog import load_catalog

        self.image_size, self.catalog = image_size, load_catalog([])
        self._envs: dict[tuple[str, str], Any] = {}
        self._env: Any = None
        self._ep: ResetRequest | None = None
        self._summary: EpisodeSummary | None = None

    def reset(self, episode_id: str, task: str, condition: str, seed: int) -> Observation:
        from services.sim.env import AbaSimEnv
        from services.sim.service import observation_message

        if (task, condition) not in self._envs:
            self._envs[task, condition] = AbaSimEnv(task, condition, image_size=self.image_size, catalog=self.catalog)
        self._env, self._ep, self._summary = self._envs[task, condition], ResetRequest(episode_id, task, condition,
                                                                                         seed), None
        obs, _info = self._env.reset(seed=seed)
        return observation_message(obs, episode_id, task, condition)

    def execute(self, chunk: Any) -> list[Observation]:
        from services.sim.service import chunk_steps

        assert self._ep is not None, "reset first"
        out = []
        for msg, summary in chunk_steps(self._env, self._ep, chunk.actions[: chunk.n_execute]):
            out.append(msg)
            self._summary = summary or self._summary
        return out

    def summary(self, timeout: float = 5.0) -> EpisodeSummary:
        assert self._summary is not None, "the episode has not ended"
        return self._summary

    def close(self) -> None:  # the scenes are kept for the next episode (as the service caches them)
        pass

    def shutdown(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()


class LocalPolicy(PolicyClient):
    """The policy service's handlers, called directly with the requests :class:`PolicyClient` makes."""

    def __init__(self, service: Any, task: str) -> None:
        self.svc, self.task, self.keys, self.retrier, self._n = service, task, Keys(), None, 0
        self._handlers = {self.keys.policy_encode: service._encode, self.keys.policy_act: service._act,
                          self.keys.policy_act_from_embeddings: service._act_from_embeddings}

    def _query(self, what: str, key: str, req: Message, expect: type[Message]) -> Message:
        reply = self._handlers[key](req)
        assert isinstance(reply, EncodeReply | ActReply)
        return reply


class LocalDetector(DetectorClient):
    """The detector service's handler, called directly."""

    def __init__(self, service: Any, task: str) -> None:
        self.svc, self.task = service, task

    def score(self, episode_id: str, step: int, z: np.ndarray) -> OODVerdict:
        return self.svc._score(EmbeddingMsg(episode_id, step, z=np.asarray(z, np.float32).reshape(-1), task=self.task))


class LocalPool:
    """The matcher service's handler in place of the :class:`~aba.runtime.clients.MatcherPool`."""

    def __init__(self, service: Any) -> None:
        self.svc, self.retries, self.recovery_s = service, 0, 0.0

    def match(self, request: MatchRequest) -> MatchReply:
        return self.svc._match(request)


class LocalExpert(ExpertClient):
    """The oracle the expert gateway runs by default, asked directly."""

    def __init__(self) -> None:
        from services.expert.oracle import OracleExpert, load_correspondences

        self.oracle = OracleExpert(load_correspondences())

    def ask(self, request: FeedbackRequest) -> FeedbackReply:
        t0 = time.monotonic()
        text = self.oracle.answer(request)
        return FeedbackReply(request.request_id, text=text, expert=self.oracle.name, latency_s=time.monotonic() - t0)


class InProcessSystem:
    """Every service's code in this process; :meth:`clients` is a :data:`ClientFactory` for
    ``run_episode(None, ..., pool=system.pool, clients=system.clients)``."""

    def __init__(self, checkpoints: Path, preload: tuple[str, ...] = ()) -> None:
        from aba.runtime.service import single_threaded_numerics
        from services.detector.service import DetectorService
        from services.matcher.service import MatcherService
        from services.policy.service import PolicyService
        from services.sim.sensors import set_render_threads
        from services.sim.service import DEFAULT_RENDER_THREADS

        single_threaded_numerics()
        set_render_threads(DEFAULT_RENDER_THREADS)  # as the sim service renders (before the first GL context)
        self.policy = PolicyService(_UNUSED, checkpoints=checkpoints)
        self.detector = DetectorService(_UNUSED, checkpoints=checkpoints)
        self.matcher = MatcherService(_UNUSED, checkpoints=checkpoints, preload=preload)
        for task in preload:  # loaded now, as the services do at start, not on the first step
            self.policy.runtime.get(task)
            self.detector.detector(task)
            self.matcher.side(task).matcher("sim")
        self.sim = LocalSim()
        self.pool = LocalPool(self.matcher)
        self.expert = LocalExpert()

    @property
    def clients(self) -> ClientFactory:
        def make(task: str, intervenes: bool, wants_expert: bool) -> EpisodeClients:
            return EpisodeClients(sim=self.sim, policy=LocalPolicy(self.policy, task),
                                  detector=LocalDetector(self.detector, task),
                                  expert=self.expert if wants_expert else None)

        return make

    def close(self) -> None:
        self.sim.shutdown()
