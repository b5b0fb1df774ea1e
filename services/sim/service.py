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
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from aba_proto import ActionChunk, Observation, ResetRequest
from aba_proto.keys import SPEC
from aba_runtime.service import RequestError, Service
from aba_runtime.transport import TransportConfig

from .episodes import Episodes
from .sensors import set_render_threads

MAX_PENDING_CHUNKS = 4
DEFAULT_RENDER_THREADS: int | None = None  # $LP_NUM_THREADS if set, else 1: see sensors.set_render_threads
RESET_TIMEOUT_S = 60.0


class SimService(Service):
    name = "sim"

    def __init__(self, transport: TransportConfig, namespace: str = "sim0", instance_id: str | None = None,
                 image_size: int = 96, catalog: list[Path] | None = None, segmentation: bool = True) -> None:
        super().__init__(transport, namespace, instance_id)
        self.episodes = Episodes(image_size, catalog, segmentation)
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
        self._physics.submit(self.episodes.close).result(timeout=10)
        self._physics.shutdown(wait=True, cancel_futures=True)

    def extra_stats(self) -> dict[str, float]:
        return {"step": float(self.episodes.step), "episodes_cached_scenes": float(self.episodes.scenes),
                "repeated_resets": float(self.episodes.repeated_resets)}

    # ------------------------------------------------------------------ handlers
    def _on_reset(self, req: ResetRequest) -> Observation:
        future = self._physics.submit(self._reset, req)
        try:
            return future.result(timeout=RESET_TIMEOUT_S)
        except TimeoutError:  # still queued or running: a retry of the same reset gets its result
            raise RequestError(f"reset of {req.episode_id} not done within {RESET_TIMEOUT_S:.0f} s",
                               code="timeout") from None

    def _reset(self, req: ResetRequest) -> Observation:
        first, new = self.episodes.reset(req)
        if new:
            self.stats["episodes"] += 1
            self._publish_obs(first)
        return first

    def _on_action(self, chunk: ActionChunk) -> None:
        if chunk.episode_id != self.episodes.episode_id:
            raise RequestError(f"ActionChunk for episode {chunk.episode_id!r}, which is not the current episode")
        self._on_physics(lambda: self._execute(chunk))

    def _execute(self, chunk: ActionChunk) -> None:
        """On the physics thread: each step's observation published as it is made, with its time
        (physics, rendering, encoding) as the server timing."""
        started = time.perf_counter()
        try:
            for msg, summary in self.episodes.run_chunk(chunk):
                self._publish_obs(msg, started)
                started = time.perf_counter()
                self.stats["steps"] += 1
                if summary is not None:
                    self._publish_episode(summary)
        except RequestError as exc:
            self.rejects.reject(self.keys.sim_action, str(exc))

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
    parser.add_argument("--catalog", action="append", type=Path, default=[], help="extra catalogue file (TOML/YAML) or folder of them, repeatable")
    parser.add_argument("--no-segmentation", action="store_true", help="do not render segmentation")
    parser.add_argument("--render-threads", type=int, default=DEFAULT_RENDER_THREADS,
                        help="threads of the software renderer (llvmpipe) per frame; 0: none besides the sim's own "
                             "(default: $LP_NUM_THREADS if set, else 1: on a machine shared with the other services "
                             "one thread beats a split frame that waits for a preempted slice)")


def build(args: argparse.Namespace, transport: TransportConfig) -> SimService:
    set_render_threads(args.render_threads)  # ValueError: a clear start-up error; before the first GL context
    return SimService(transport, args.namespace, args.instance_id, image_size=args.image_size, catalog=args.catalog,
                      segmentation=not args.no_segmentation)
