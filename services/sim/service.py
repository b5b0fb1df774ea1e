"""The sim service's Zenoh adapter: episodes of the Franka Panda tasks over Zenoh.

Keys (see proto/KEYS.md):

* ``sim/reset`` (queryable, ResetRequest → Observation): build the condition's scene (cached per
  task and condition), reset from the seed, publish and return the first observation. A reset is
  idempotent per episode id: the same request again (a controller's retry, or a copy still
  queued after its caller gave up) gets the episode's first observation back and leaves the
  episode in progress alone, so no step is ever executed twice.
* ``sim/action`` (subscriber, ActionChunk): execute the chunk's first ``n_execute`` targets, one
  per control step, publishing an Observation on ``sim/obs`` after each. A chunk for another
  episode, or whose ``start_step`` is not the current step (stale or from the future), is refused
  with a logged reason. When the episode ends (task done or step limit) the last observation has
  ``done=True`` and an EpisodeSummary goes out on ``sim/episode``.

Physics and rendering run on one worker thread (MuJoCo's EGL context belongs to the thread
that made it): Zenoh callbacks only hand work to it.
"""

from __future__ import annotations

import argparse
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from aba.domain.catalog import CatalogError, load_catalog
from aba.runtime.service import RequestError, Service
from aba.runtime.transport import TransportConfig
from aba_proto import ActionChunk, EpisodeSummary, Observation, ResetRequest
from aba_proto.keys import SPEC

from .env import AbaSimEnv
from .sensors import set_render_threads

MAX_PENDING_CHUNKS = 4
DEFAULT_RENDER_THREADS: int | None = None  # $LP_NUM_THREADS if set, else 1: see sensors.set_render_threads
RESET_TIMEOUT_S = 60.0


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


class SimService(Service):
    name = "sim"

    def __init__(self, transport: TransportConfig, namespace: str = "sim0", instance_id: str | None = None,
                 image_size: int = 96, catalog: list[Path] | None = None, segmentation: bool = True) -> None:
        super().__init__(transport, namespace, instance_id)
        self.image_size = image_size
        self.catalog_files = catalog or []
        self.segmentation = segmentation
        self.catalog = load_catalog(self.catalog_files)  # a CatalogError stops start-up with the file named
        self._envs: dict[tuple[str, str], AbaSimEnv] = {}
        self._env: AbaSimEnv | None = None
        self._episode: ResetRequest | None = None
        self._first: Observation | None = None  # the current episode's first observation (repeated resets)
        self._step = 0
        self._done = False
        self._physics = ThreadPoolExecutor(max_workers=1, thread_name_prefix="sim-physics")
        self._pending = threading.Semaphore(MAX_PENDING_CHUNKS)

    def setup(self) -> None:
        # the steps publish as they go, the puts on the outbox thread in order (the summary after the
        # last observation): the next step does not wait for Zenoh
        self._publish_obs = self.publisher(SPEC.sim_obs, background=True)
        self._publish_episode = self.publisher(SPEC.sim_episode, background=True)
        self.queryable(SPEC.sim_reset, self._on_reset)
        self.subscriber(SPEC.sim_action, self._on_action)

    def teardown(self) -> None:
        self._physics.submit(self._close_envs).result(timeout=10)
        self._physics.shutdown(wait=True, cancel_futures=True)

    def _close_envs(self) -> None:
        for env in self._envs.values():
            env.close()

    def extra_stats(self) -> dict[str, float]:
        return {"step": float(self._step), "episodes_cached_scenes": float(len(self._envs))}

    # ------------------------------------------------------------------ handlers
    def _env_for(self, task: str, condition: str) -> AbaSimEnv:
        key = (task, condition)
        if key not in self._envs:
            try:
                self._envs[key] = AbaSimEnv(task, condition, image_size=self.image_size, catalog=self.catalog,
                                            render_segmentation=self.segmentation)
            except (CatalogError, KeyError, ValueError) as exc:
                raise RequestError(str(exc), code="unknown-name") from None
        return self._envs[key]

    def _on_reset(self, req: ResetRequest | None) -> Observation:
        assert req is not None
        future = self._physics.submit(self._reset, req)
        try:
            return future.result(timeout=RESET_TIMEOUT_S)
        except TimeoutError:  # still queued or running: a retry of the same reset gets its result
            raise RequestError(f"reset of {req.episode_id} not done within {RESET_TIMEOUT_S:.0f} s",
                               code="timeout") from None

    def _reset(self, req: ResetRequest) -> Observation:
        ep = self._episode
        if ep is not None and self._first is not None and ep.episode_id == req.episode_id:
            if (ep.task, ep.condition, ep.seed) != (req.task, req.condition, req.seed):
                raise RequestError(f"episode {req.episode_id!r} was already reset with another task, condition "
                                   "or seed", code="bad-request")
            self.stats["repeated_resets"] += 1
            return self._first  # the same reset again: the episode in progress goes on untouched
        env = self._env_for(req.task, req.condition)
        obs, _info = env.reset(seed=req.seed)
        self._env, self._episode, self._step, self._done = env, req, int(obs["step"]), False
        msg = observation_message(obs, req.episode_id, req.task, req.condition)
        self._first = msg
        self.stats["episodes"] += 1
        self._publish_obs(msg)
        return msg

    def _on_action(self, chunk: ActionChunk) -> None:
        if self._episode is None or chunk.episode_id != self._episode.episode_id:
            raise RequestError(f"ActionChunk for episode {chunk.episode_id!r}, which is not the current episode")
        self._on_physics(lambda: self._execute(chunk))

    def _execute(self, chunk: ActionChunk) -> None:
        try:
            self._run_chunk(chunk)
        except RequestError as exc:
            self.rejects.reject(self.keys.sim_action, str(exc))

    def _run_chunk(self, chunk: ActionChunk) -> None:
        """Execute ``chunk`` on the physics thread, publishing each step's observation;
        RequestError (why) for a chunk of another episode, after its end, or not at the current step."""
        ep, env = self._episode, self._env
        if ep is None or env is None or chunk.episode_id != ep.episode_id:
            raise RequestError("ActionChunk for an episode that was reset meanwhile")
        if self._done:
            raise RequestError("ActionChunk after the episode ended")
        if chunk.start_step != self._step:
            raise RequestError(f"stale ActionChunk: start_step {chunk.start_step} != current step {self._step}")
        started = time.perf_counter()  # each observation carries its step's time: physics, rendering, encoding
        for msg, summary in chunk_steps(env, ep, chunk.actions[: chunk.n_execute]):
            self._step, self._done = msg.step, msg.done
            self._publish_obs(msg, started)
            started = time.perf_counter()
            self.stats["steps"] += 1
            if summary is not None:
                self._publish_episode(summary)

    def _on_physics(self, job: Callable[[], None]) -> None:
        """Run ``job`` (a chunk from ``sim/action``) on the physics thread, holding one
        of MAX_PENDING_CHUNKS slots; RequestError when every slot is taken."""
        if not self._pending.acquire(blocking=False):
            raise RequestError("action queue full (chunks arrive faster than they execute)")

        def guarded() -> None:
            try:
                job()
            except Exception:
                self.log.exception("a job on the physics thread failed")
            finally:
                self._pending.release()

        self._physics.submit(guarded)



def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--image-size", type=int, default=96, help="camera resolution in pixels (square)")
    parser.add_argument("--catalog", action="append", type=Path, default=[], help="extra catalogue file (TOML/YAML)")
    parser.add_argument("--no-segmentation", action="store_true", help="do not render segmentation")
    parser.add_argument("--render-threads", type=int, default=DEFAULT_RENDER_THREADS,
                        help="threads of the software renderer (llvmpipe) per frame; 0: none besides the sim's own "
                             "(default: $LP_NUM_THREADS if set, else 1: on a machine shared with the other services "
                             "one thread beats a split frame that waits for a preempted slice)")


def build(args: argparse.Namespace, transport: TransportConfig) -> SimService:
    set_render_threads(args.render_threads)  # ValueError: a clear start-up error; before the first GL context
    return SimService(transport, args.namespace, args.instance_id, image_size=args.image_size, catalog=args.catalog,
                      segmentation=not args.no_segmentation)
