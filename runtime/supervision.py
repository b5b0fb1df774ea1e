"""What the launcher runs and the rules it supervises them by, as plain data and arithmetic.

:class:`ProcessSpec` / :func:`default_specs`: the processes (service name, instance id, extra
flags); :data:`POOLED`: the services run as a pool of interchangeable workers.
:class:`RestartPolicy` (compose's ``restart:``, with back-off and a crash-loop budget, all in
seconds) and :class:`RestartHistory` (one instance's restarts under it, the clock passed in)
decide whether and after how long an exited process is started again. No processes and no Zenoh
here: :mod:`aba_runtime.launcher` does the starting and watching, and these are testable alone.
"""

from __future__ import annotations

import collections
import signal
import subprocess
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

from aba_proto import SERVICES
from aba_runtime.settings import setting, validate

__all__ = ["POOLED", "RESTART_MODES", "NoRestart", "ProcessSpec", "RestartHistory", "RestartPolicy",
           "default_specs", "describe_exit"]

RESTART_MODES = ("never", "on-failure", "always")
#: services run as a pool of interchangeable workers: losing one for good leaves the others serving
POOLED = frozenset({"matcher"})


class NoRestart(Exception):
    """The policy does not restart an exited process; the message says why."""


@dataclass(frozen=True)
class RestartPolicy:
    """When and how soon the launcher restarts a service that exited (compose's ``restart:``).

    ``on-failure`` restarts after a non-zero exit code or a signal, ``always`` after any exit,
    ``never`` reports the exit only. The n-th consecutive quick failure waits
    ``backoff_s · 2^(n-1)``, at most ``max_backoff_s``; a run that lasted ``reset_after_s``
    starts the sequence over. More than ``max_restarts`` restarts of one instance within
    ``window_s`` is a crash loop: the launcher gives up on it.
    """

    mode: str = setting("on-failure", "restart a service that exits: never, on-failure (non-zero exit code or "
                        "signal) or always", choices=RESTART_MODES, flag="--restart")
    backoff_s: float = setting(0.5, "seconds before the first restart; doubles with each quick failure",
                               min=0.01, max=600, flag="--restart-backoff")
    max_backoff_s: float = setting(10.0, "the longest wait before a restart (s)", min=0.01, max=3600,
                                   flag="--restart-max-backoff")
    reset_after_s: float = setting(30.0, "a service up this long (s) starts again from the first back-off",
                                   min=0.1, flag="--restart-reset-after")
    max_restarts: int = setting(5, "restarts of one service within --restart-window before the launcher gives "
                                "up and stops", min=0, max=10_000, flag="--max-restarts")
    window_s: float = setting(60.0, "the window (s) --max-restarts counts in", min=0.1, flag="--restart-window")

    def __post_init__(self) -> None:
        validate(self)
        if self.max_backoff_s < self.backoff_s:
            raise ValueError(f"RestartPolicy.max_backoff_s ({self.max_backoff_s}) must be >= backoff_s ({self.backoff_s})")

    def restarts(self, returncode: int) -> bool:
        """Does an exit with ``returncode`` (negative: killed by that signal) call for a restart?"""
        return self.mode == "always" or (self.mode == "on-failure" and returncode != 0)

    def backoff(self, failures: int) -> float:
        """The wait before the restart after ``failures`` (≥ 1) consecutive quick failures."""
        return min(self.max_backoff_s, self.backoff_s * 2.0 ** min(max(failures, 1) - 1, 64))


@dataclass
class RestartHistory:
    """One instance's restarts under a policy: the arithmetic only, the clock passed in."""

    policy: RestartPolicy
    count: int = 0  # restarts so far
    streak: int = 0  # consecutive quick failures: sets the next back-off
    recent: collections.deque[float] = field(default_factory=collections.deque)  # restart times in the window

    def on_exit(self, returncode: int, uptime_s: float, now: float) -> float:
        """Seconds to wait before restarting after an exit; raises :class:`NoRestart` saying why not."""
        p = self.policy
        if not p.restarts(returncode):
            raise NoRestart(f"not restarted (--restart {p.mode})")
        while self.recent and now - self.recent[0] > p.window_s:
            self.recent.popleft()
        if len(self.recent) >= p.max_restarts:
            raise NoRestart(f"crash loop: {len(self.recent)} restarts within {p.window_s:g} s "
                            f"(--max-restarts {p.max_restarts}); giving up")
        self.streak = 1 if uptime_s >= p.reset_after_s else self.streak + 1
        self.count += 1
        self.recent.append(now)
        return p.backoff(self.streak)


def describe_exit(returncode: int) -> str:
    """``exit code 1`` or ``killed by SIGKILL``."""
    if returncode < 0:
        try:
            return f"killed by {signal.Signals(-returncode).name}"
        except ValueError:
            return f"killed by signal {-returncode}"
    return f"exit code {returncode}"


@dataclass(frozen=True)
class ProcessSpec:
    """One process to start: service name, instance id, extra flags for its entry point, and the
    interpreter that runs it (default: this one's; e.g. LeRobot's environment for its policy)."""

    service: str
    instance_id: str
    extra_args: tuple[str, ...] = ()
    python: str | None = None


def default_specs(matchers: int = 1, extra: dict[str, Sequence[str]] | None = None,
                  python: dict[str, str] | None = None) -> list[ProcessSpec]:
    """One instance of each service, ``matchers`` matcher workers; ``python``: the interpreter
    of the services that run in another environment."""
    if matchers < 1:
        raise ValueError("--matchers must be >= 1")
    extra = extra or {}
    specs = []
    for name in SERVICES:
        count = matchers if name == "matcher" else 1
        specs += [ProcessSpec(name, f"{name}-{i}", tuple(extra.get(name, ())), (python or {}).get(name))
                  for i in range(count)]
    return specs


@dataclass
class Child:
    """A supervised instance (the launcher's): its current process and its restart bookkeeping."""

    spec: ProcessSpec
    proc: subprocess.Popen[str]
    pump: threading.Thread
    history: RestartHistory
    started_at: float = field(default_factory=time.monotonic)
    seen_up: bool = False  # its liveliness token appeared at least once (this run or an earlier one)
    restart_at: float | None = None  # waiting to be restarted at this time
    down_since: float | None = None  # exited, not back yet
    done: bool = False  # exited and will not be restarted
