"""The sim service's core, without transport: episodes of the Franka Panda tasks, one at a time.

:meth:`Episodes.reset` builds the condition's scene (cached per task and condition) and resets it
from the seed; a reset is idempotent per episode id (the same request again gets the episode's
first observation back and leaves the episode in progress alone). :meth:`Episodes.run_chunk`
executes a chunk's actions, one per control step, yielding each step's Observation (with the
EpisodeSummary beside the last one when the episode ends); a chunk for another episode, after its
end, or not at the current step is refused (``RequestError``), so no step is executed twice.
The Zenoh adapter (:mod:`.service`) runs these on its physics thread and publishes what they yield.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from aba_domain.catalog import CatalogError, load_catalog
from aba_proto import ActionChunk, EpisodeSummary, Observation, ResetRequest
from aba_runtime.service import RequestError

from .env import AbaSimEnv


def observation_message(obs: dict, episode_id: str, task: str, condition: str, done: bool = False) -> Observation:
    """The env's observation dict → an Observation message."""
    return Observation(
        episode_id=episode_id, step=int(obs["step"]), sim_time=float(obs["sim_time"]),
        proprio=np.asarray(obs["proprio"], dtype=np.float32), images=dict(obs["images"]),
        segmentation=dict(obs["segmentation"]) if obs.get("segmentation") else None,
        task=task, condition=condition, done=done,
    )


def chunk_steps(env: AbaSimEnv, ep: ResetRequest,
                actions: np.ndarray) -> Iterator[tuple[Observation, EpisodeSummary | None]]:
    """Execute ``actions`` (n, 10), one per control step: each step's Observation, with the
    episode's EpisodeSummary beside the last one when the episode ends there (then it stops)."""
    for action in actions:
        obs, _r, terminated, truncated, _info = env.step(action)
        done = bool(terminated or truncated)
        msg = observation_message(obs, ep.episode_id, ep.task, ep.condition, done=done)
        if not done:
            yield msg, None
            continue
        summary = env.episode_summary()
        yield msg, EpisodeSummary(episode_id=ep.episode_id, task=ep.task, condition=ep.condition, seed=ep.seed,
                                  steps=msg.step, subgoals={k: bool(v) for k, v in summary["subgoals"].items()},
                                  success=bool(summary["success"]), reason=str(summary.get("reason", "")))
        return


class Episodes:
    """The episode in progress and the scenes built so far (call from one thread: MuJoCo's
    rendering context belongs to the thread that made it)."""

    def __init__(self, image_size: int = 96, catalog: list[Path] | None = None, segmentation: bool = True) -> None:
        self.image_size, self.segmentation = image_size, segmentation
        self.catalog = load_catalog(catalog or [])  # a CatalogError stops start-up with the file named
        self.repeated_resets = 0
        self.step, self.done = 0, False
        self._envs: dict[tuple[str, str], AbaSimEnv] = {}
        self._env: AbaSimEnv | None = None
        self._episode: ResetRequest | None = None
        self._first: Observation | None = None  # the current episode's first observation (repeated resets)
        table = self.catalog.labels()
        #: the segmentation's label table (id i → name), sent with each episode's first observation
        self.label_names = [table[i] for i in range(len(table))]

    @property
    def episode_id(self) -> str | None:
        return None if self._episode is None else self._episode.episode_id

    @property
    def scenes(self) -> int:
        return len(self._envs)

    def _env_for(self, task: str, condition: str) -> AbaSimEnv:
        key = (task, condition)
        if key not in self._envs:
            try:
                self._envs[key] = AbaSimEnv(task, condition, image_size=self.image_size, catalog=self.catalog,
                                            render_segmentation=self.segmentation)
            except (CatalogError, KeyError, ValueError) as exc:
                raise RequestError(f"{exc} (this sim knows the conditions of its catalogue: start the system with "
                                   "--catalog FILE, e.g. `aba up --catalog FILE`, to add yours)",
                                   code="unknown-name") from None
        return self._envs[key]

    def reset(self, req: ResetRequest) -> tuple[Observation, bool]:
        """The episode's first observation, and whether it is new (False: the same reset again)."""
        ep = self._episode
        if ep is not None and self._first is not None and ep.episode_id == req.episode_id:
            if (ep.task, ep.condition, ep.seed) != (req.task, req.condition, req.seed):
                raise RequestError(f"episode {req.episode_id!r} was already reset with another task, condition "
                                   "or seed", code="bad-request")
            self.repeated_resets += 1
            return self._first, False  # the same reset again: the episode in progress goes on untouched
        env = self._env_for(req.task, req.condition)
        obs, _info = env.reset(seed=req.seed)
        self._env, self._episode, self.step, self.done = env, req, int(obs["step"]), False
        first = observation_message(obs, req.episode_id, req.task, req.condition)
        self._first = dataclasses.replace(first, label_names=self.label_names)
        return self._first, True

    def run_chunk(self, chunk: ActionChunk) -> Iterator[tuple[Observation, EpisodeSummary | None]]:
        """Execute ``chunk``'s first ``n_execute`` actions; RequestError (why) for a chunk of another
        episode, after its end, or not at the current step."""
        ep, env = self._episode, self._env
        if ep is None or env is None or chunk.episode_id != ep.episode_id:
            raise RequestError("ActionChunk for an episode that was reset meanwhile")
        if self.done:
            raise RequestError("ActionChunk after the episode ended")
        if chunk.start_step != self.step:
            raise RequestError(f"stale ActionChunk: start_step {chunk.start_step} != current step {self.step}")
        for msg, summary in chunk_steps(env, ep, chunk.actions[: chunk.n_execute]):
            self.step, self.done = msg.step, msg.done
            yield msg, summary

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()
