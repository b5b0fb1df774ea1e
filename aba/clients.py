"""Caller-side clients of the services, for controllers, tools and tests.

They hide key names and the msgpack envelope: a method takes and returns message objects, and a
refused query raises :class:`ServiceError` with the service's ``ErrorReply`` reason.
"""

from __future__ import annotations

import queue
import time

import numpy as np
import zenoh

from aba_proto import (
    ActFromEmbeddingsRequest,
    ActionChunk,
    ActReply,
    ActRequest,
    EncodeReply,
    EncodeRequest,
    EpisodeSummary,
    ErrorReply,
    Keys,
    Message,
    Observation,
    ProtocolError,
    ResetRequest,
    decode,
)


class ServiceError(RuntimeError):
    """A query was refused (ErrorReply), timed out, or had no answerer."""

    def __init__(self, reason: str, code: str = "error") -> None:
        super().__init__(reason)
        self.code = code


def query(session: zenoh.Session, key: str, request: Message | None, expect: type[Message], timeout: float = 10.0) -> Message:
    """One request → one reply of type ``expect`` from the first answering queryable on ``key``."""
    payload = request.encode() if request is not None else None
    for reply in session.get(key, payload=payload, timeout=timeout):
        if reply.ok is not None:
            return decode(reply.ok.payload.to_bytes(), expect)
        raw = reply.err.payload.to_bytes()
        try:
            err = decode(raw, ErrorReply)
        except ProtocolError:
            raise ServiceError(f"{key}: {raw[:200]!r}", "timeout" if b"Timeout" in raw else "error") from None
        raise ServiceError(f"{key}: {err.reason}", err.code)
    raise ServiceError(f"{key}: no service answered", "unavailable")


class SimClient:
    """Drives the sim service: reset an episode, execute action chunks, collect observations."""

    def __init__(self, session: zenoh.Session, keys: Keys, timeout: float = 30.0) -> None:
        self.session, self.keys, self.timeout = session, keys, timeout
        self._obs: queue.Queue[Observation] = queue.Queue()
        self._summaries: queue.Queue[EpisodeSummary] = queue.Queue()
        self._episode = ""
        self._subs = [
            session.declare_subscriber(keys.sim_obs, lambda s: self._on(s, Observation, self._obs)),
            session.declare_subscriber(keys.sim_episode, lambda s: self._on(s, EpisodeSummary, self._summaries)),
        ]

    def _on(self, sample: zenoh.Sample, cls: type[Message], q: queue.Queue) -> None:
        try:
            msg = decode(sample.payload.to_bytes(), cls)
        except ProtocolError:
            return
        if msg.episode_id == self._episode:
            q.put(msg)

    def reset(self, episode_id: str, task: str, condition: str, seed: int) -> Observation:
        self._episode = episode_id
        for q in (self._obs, self._summaries):
            while not q.empty():
                q.get_nowait()
        first = query(self.session, self.keys.sim_reset, ResetRequest(episode_id, task, condition, seed), Observation,
                      timeout=self.timeout)
        self._drain_until(first.step)
        return first  # type: ignore[return-value]

    def _drain_until(self, step: int) -> None:
        """Drop the published copies of observations up to ``step`` (the reset reply already has it)."""
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            try:
                if self._obs.get(timeout=0.05).step >= step:
                    return
            except queue.Empty:
                continue

    def execute(self, chunk: ActionChunk) -> list[Observation]:
        """Send a chunk and wait for its observations (fewer when the episode ends inside it)."""
        self.session.put(self.keys.sim_action, chunk.encode())
        out: list[Observation] = []
        deadline = time.monotonic() + self.timeout
        while len(out) < chunk.n_execute:
            left = deadline - time.monotonic()
            if left <= 0:
                raise ServiceError(f"sim: no observation for step {chunk.start_step + len(out) + 1} within {self.timeout:.0f} s",
                                   "timeout")
            try:
                obs = self._obs.get(timeout=left)
            except queue.Empty:
                continue
            if obs.step <= chunk.start_step:
                continue
            out.append(obs)
            if obs.done:
                break
        return out

    def summary(self, timeout: float = 5.0) -> EpisodeSummary:
        try:
            return self._summaries.get(timeout=timeout)
        except queue.Empty:
            raise ServiceError("sim: no episode summary", "timeout") from None

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


class PolicyClient:
    """The policy service's embedding and action APIs (see services/policy/service.py)."""

    def __init__(self, session: zenoh.Session, keys: Keys, task: str, timeout: float = 30.0) -> None:
        self.session, self.keys, self.task, self.timeout = session, keys, task, timeout
        self._n = 0

    def _rid(self) -> str:
        self._n += 1
        return f"{id(self):x}-{self._n}"

    def encode(self, images: dict[str, np.ndarray], proprio: np.ndarray) -> np.ndarray:
        """(B, H, W, 3) per camera, (B, 10) → z (B, D)."""
        req = EncodeRequest(self._rid(), self.task, images=images, proprio=np.asarray(proprio, np.float32))
        return query(self.session, self.keys.policy_encode, req, EncodeReply, self.timeout).z  # type: ignore[attr-defined]

    def act(self, images: dict[str, np.ndarray], proprio: np.ndarray, seed: int = 0) -> ActReply:
        """One history (To, H, W, 3) per camera, (To, 10) → plan (1, Tp, 10) and its z (1, To, D)."""
        req = ActRequest(self._rid(), self.task, images=images, proprio=np.asarray(proprio, np.float32), seed=seed)
        return query(self.session, self.keys.policy_act, req, ActReply, self.timeout)  # type: ignore[return-value]

    def act_from_embeddings(self, z: np.ndarray, seed: int = 0, shared_noise: bool = False) -> ActReply:
        """(B, To, D) → plans (B, Tp, 10), one batched forward pass."""
        req = ActFromEmbeddingsRequest(self._rid(), self.task, z=np.asarray(z, np.float32), seed=seed,
                                       shared_noise=shared_noise)
        return query(self.session, self.keys.policy_act_from_embeddings, req, ActReply, self.timeout)  # type: ignore[return-value]
