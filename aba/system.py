"""A running system for experiments: the services launched on loopback (or an existing system
joined), one client session, one matcher pool — shared by ``aba rollout``, ``aba demo`` and
``aba lab eval``.

    with System(SystemOptions(preload=("sweep-trash",))) as system:
        rec = system.episode("sweep-trash", "doritos", seed=1000, method="aba")

The services' logs go to ``SystemOptions.log_path`` (the console stays readable); the processes
are ended by pid when the block exits. A started system is supervised under
``SystemOptions.restart`` (default ``on-failure``: a service that dies is restarted, and the
episode in progress recovers through the retries of ``SystemOptions.retry``); a service the
launcher gives up on (a crash loop) stops the run with :class:`LaunchError` before the next episode.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from aba.loop.episode import AbaConfig, ChunkInfo, EpisodeRecord
from aba.loop.rollout import run_episode
from aba_domain import methods
from aba_proto import Keys, Observation
from aba_runtime.launcher import Launcher, LaunchError
from aba_runtime.pool import MatcherPool
from aba_runtime.retry import RetryPolicy
from aba_runtime.supervision import RestartPolicy, default_specs
from aba_runtime.transport import client_config, free_port, open_session


def command_line() -> str:
    """This process's ``aba`` command line, shell-quoted (for records and reports)."""
    import shlex
    import sys

    return shlex.join(["aba", *sys.argv[1:]])


class InputError(ValueError):
    """A bad task, condition, method or user file, found before anything starts."""


#: the policies a system can serve, and where each one's checkpoints are by default: this
#: project's diffusion policy, or LeRobot's (served from LeRobot's own environment)
POLICY_BACKENDS: dict[str, Path] = {"aba": Path("checkpoints"), "lerobot": Path("checkpoints") / "lerobot"}


def policy_backend(name: str, checkpoints: Path | None = None) -> tuple[Path, str | None]:
    """``(checkpoints folder, the policy service's interpreter)`` of a policy backend
    (:data:`POLICY_BACKENDS`; ``None``: this interpreter); InputError for an unknown one or a
    missing LeRobot environment."""
    if name not in POLICY_BACKENDS:
        raise InputError(f"unknown policy backend {name!r}: choose from {', '.join(POLICY_BACKENDS)}")
    folder = checkpoints if checkpoints is not None else POLICY_BACKENDS[name]
    if name == "aba":
        return folder, None
    from services.policy.lerobot.environment import LeRobotEnvError, lerobot_python

    try:
        return folder, str(lerobot_python())
    except LeRobotEnvError as exc:
        raise InputError(str(exc)) from None


@dataclass(frozen=True)
class SystemOptions:
    checkpoints: Path = Path("checkpoints")
    catalog: Sequence[Path] = ()
    expert_file: Sequence[Path] = ()
    matchers: int = 1
    expert_timeout: float = 30.0
    preload: Sequence[str] = ()  # tasks the matcher workers load at start-up
    namespace: str = "sim0"
    connect: str | None = None  # join a running system instead of starting one
    log_path: Path = field(default_factory=lambda: Path("runs") / "services.log")
    ready_timeout: float = 90.0
    lambda_q: float | None = None  # the matcher's proprioceptive filter radius (m); None: the matcher's default
    restart: RestartPolicy = field(default_factory=RestartPolicy)  # supervision of a started system (on-failure)
    retry: RetryPolicy = field(default_factory=RetryPolicy)  # the control loop's retries of repeatable queries
    expert_args: Sequence[str] = ()  # more flags for the expert gateway (e.g. --memory FILE --confirm-proposals)
    policy_python: str | None = None  # the policy service's interpreter (LeRobot's environment); None: this one


def check_user_files(catalog: Sequence[Path] = (), expert_file: Sequence[Path] = ()) -> None:
    """Raise :class:`InputError` naming a user file (or folder of them) that is missing or does
    not validate: catalogue files, the oracle's correspondence files."""
    from aba_domain.catalog import CatalogError, load_catalog
    from services.expert.oracle import ExpertFileError, load_correspondences

    for f in [*catalog, *expert_file]:
        if not Path(f).exists():
            raise InputError(f"{f}: no such file or folder")
    try:
        load_correspondences(list(expert_file))
        load_catalog(list(catalog))
    except (CatalogError, ExpertFileError) as exc:
        raise InputError(str(exc)) from None


def check_inputs(task: str, conditions: Sequence[str], method_names: Sequence[str] = (),
                 catalog: Sequence[Path] = (), expert_file: Sequence[Path] = ()) -> None:
    """Raise :class:`InputError` naming the first bad argument or file (``conditions`` checked
    against the catalogue with ``catalog``)."""
    from aba_domain.catalog import CatalogError, check_task, load_catalog

    for m in method_names:
        try:
            methods.get(m)
        except ValueError as exc:
            raise InputError(str(exc)) from None
    check_user_files(catalog, expert_file)
    try:
        check_task(task)
        cat = load_catalog(list(catalog))
        for c in conditions:
            cat.condition(c, task)
    except CatalogError as exc:
        raise InputError(str(exc)) from None


class System:
    """Context manager: the services (started or joined), a session and a matcher pool."""

    def __init__(self, options: SystemOptions | None = None) -> None:
        self.options = options or SystemOptions()
        self.launcher: Launcher | None = None
        self._log: IO[str] | None = None
        self.session = None
        self.pool: MatcherPool | None = None
        self.keys = Keys(self.options.namespace)
        self._frames: dict[str, Any] = {}

    def _specs(self) -> list:
        o = self.options
        ck = ["--checkpoints", str(o.checkpoints)]
        cat = [a for f in o.catalog for a in ("--catalog", str(f))]
        preload = [a for t in o.preload for a in ("--preload", t)] or ["--no-preload"]
        lq = [] if o.lambda_q is None else ["--lambda-q", str(o.lambda_q)]
        extra = {"policy": ck, "detector": ck, "sim": cat, "matcher": [*ck, *preload, *cat, *lq],
                 "expert": ["--timeout", str(o.expert_timeout), *ck,
                            *[a for f in o.expert_file for a in ("--expert-file", str(f))], *o.expert_args]}
        return default_specs(o.matchers, extra, {"policy": o.policy_python} if o.policy_python else None)

    def __enter__(self) -> System:
        o = self.options
        try:
            if o.connect is None:
                o.log_path.parent.mkdir(parents=True, exist_ok=True)
                self._log = o.log_path.open("w")
                log = self._log
                self.launcher = Launcher(namespace=o.namespace, port=free_port(), specs=self._specs(),
                                         sink=lambda name, line: print(f"{name} | {line}", file=log, flush=True),
                                         restart=o.restart,
                                         on_event=lambda msg: print(f"launcher | {msg}", file=log, flush=True))
                self.launcher.start()
                self.launcher.wait_ready(o.ready_timeout)
                # the controller queries through the hub's own session: a client session to a hub
                # in this very process would add a loopback hop to every request and reply
                self.session = self.launcher.session
            else:
                self.session = open_session(client_config(o.connect))
            self.pool = MatcherPool(self.session, self.keys, retry=o.retry)
        except BaseException:
            self.close()
            raise
        return self

    def episode(self, task: str, condition: str, seed: int, method: str = "vanilla", config: AbaConfig | None = None,
                on_obs: Callable[[Observation], None] | None = None,
                on_chunk: Callable[[ChunkInfo], None] | None = None) -> EpisodeRecord:
        assert self.session is not None and self.pool is not None, "use System as a context manager"
        if self.launcher is not None and self.launcher.failure is not None:
            raise LaunchError(f"a service stays down: {self.launcher.failure}")
        if methods.get(method).intervenes:
            self.pool.wait_for(1, timeout=self.options.ready_timeout)
        return run_episode(self.session, self.keys, task, condition, seed, method, config=config, pool=self.pool,
                           on_obs=on_obs, on_chunk=on_chunk, id_frames=self._id_frames(task), name_scene=True,
                           retry=self.options.retry)

    def _id_frames(self, task: str) -> Callable[[int, int, int], np.ndarray]:
        """Draws retrieved ID frames for the expert's questions (:class:`aba.video.IdFrames`: the
        checkpoint's ID frames with the row's plan); loaded on first use."""
        from aba.video import IdFrames

        if task not in self._frames:
            self._frames[task] = IdFrames(self.options.checkpoints / task, task)
        return self._frames[task].frame

    def close(self) -> None:
        if self.pool is not None:
            self.pool.close()
            self.pool = None
        if self.session is not None:
            if self.launcher is None or self.session is not self.launcher.session:
                self.session.close()  # the hub's own session closes with the launcher
            self.session = None
        if self.launcher is not None:
            self.launcher.stop()
            self.launcher = None
        if self._log is not None:
            self._log.close()
            self._log = None

    def __exit__(self, *exc: object) -> None:
        self.close()
