"""Fault injection: episodes run through a supervised system while its services are SIGKILLed.

:func:`run_faults` drives a :class:`~aba_runtime.launcher.Launcher` started with a restart
policy: one thread runs episodes back to back (:func:`aba.loop.rollout.run_episode`, with
retries, so an episode rides over a restarted service), another (:class:`FaultInjector`) kills a
random instance every ``every_s`` seconds (uniform jitter ±50 %) until ``faults`` have been
injected or ``max_s`` seconds have passed. It only kills when every instance is up, never the
same instance twice in a row, and times each recovery: from the SIGKILL to the restarted
instance's liveliness token (declared once it has loaded its models and can answer), capped at
``recovery_cap_s``. The hub (the launcher itself) is not a victim: its death ends the system
by design.

Every episode is audited against the sim's own step stream (:mod:`aba_lab.chaos.audit`): an
episode that ran to its end must show each control step once; one the sim's death ended
("sim lost") a gapless prefix.
"""

from __future__ import annotations

import logging
import random
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field

from aba.loop.episode import EpisodeRecord
from aba.loop.rollout import run_episode
from aba_lab.chaos.audit import StepAudit
from aba_proto import Observation
from aba_runtime.launcher import Launcher
from aba_runtime.pool import MatcherPool
from aba_runtime.retry import RetryPolicy
from aba_runtime.transport import client_config, open_session

log = logging.getLogger(__name__)


@dataclass
class Fault:
    """One SIGKILL: the instance, when (s since the run started), the episode it hit (if any) and
    how long until the instance was back (None: not within the cap)."""

    instance: str
    service: str
    at_s: float
    episode: str = ""
    recovery_s: float | None = None


@dataclass
class EpisodeOutcome:
    """One episode of the fault run and its audit."""

    episode_id: str
    condition: str
    seed: int
    success: bool
    ended: str  # "completed" (ran to the sim's verdict), "sim lost", or "error"
    reason: str
    steps: int
    seen: int
    lost: int
    duplicated: int
    out_of_order: int
    retries: dict[str, int]
    recovery_s: float
    faults: int = 0  # faults injected while it ran


@dataclass
class FaultRun:
    faults: list[Fault] = field(default_factory=list)
    episodes: list[EpisodeOutcome] = field(default_factory=list)
    wall_s: float = 0.0
    restarts: dict[str, int] = field(default_factory=dict)
    failure: str | None = None

    def to_json(self) -> dict:
        return asdict(self)


class FaultInjector:
    """Kills one random live instance every ``every_s`` s (jittered) and times its recovery."""

    def __init__(self, launcher: Launcher, victims: Sequence[str], every_s: float, faults: int, deadline: float,
                 rng: random.Random, recovery_cap_s: float = 60.0,
                 current_episode: Callable[[], str] = lambda: "",
                 on_fault: Callable[[int], None] | None = None) -> None:
        self.launcher, self.victims, self.every_s, self.max_faults = launcher, list(victims), every_s, faults
        self.deadline, self.rng, self.cap = deadline, rng, recovery_cap_s
        self.current_episode, self.on_fault = current_episode, on_fault
        self.faults: list[Fault] = []
        self.t0 = time.monotonic()
        self.stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="chaos-faults", daemon=True)

    def start(self) -> None:
        self.t0 = time.monotonic()
        self._thread.start()

    def join(self, timeout: float) -> None:
        self._thread.join(timeout)

    def done(self) -> bool:
        return not self._thread.is_alive()

    def _all_up(self) -> bool:
        return {(s.service, s.instance_id) for s in self.launcher.specs} <= self.launcher.alive

    def _wait(self, seconds: float) -> bool:
        """Sleep ``seconds`` unless stopped or past the deadline; True to go on."""
        seconds = min(seconds, max(0.0, self.deadline - time.monotonic()))
        return not self.stop.wait(seconds) and time.monotonic() < self.deadline

    def _run(self) -> None:
        last = ""
        while len(self.faults) < self.max_faults and self._wait(self.every_s * self.rng.uniform(0.5, 1.5)):
            while not self._all_up():  # kill only into a whole system
                if not self._wait(0.2):
                    return
            victim = self.rng.choice([v for v in self.victims if v != last] or self.victims)
            service = next(s.service for s in self.launcher.specs if s.instance_id == victim)
            before = self.launcher.restart_counts()[victim]
            fault = Fault(victim, service, round(time.monotonic() - self.t0, 3), self.current_episode())
            t_kill = time.monotonic()
            self.launcher.kill(victim)  # SIGKILL, a process this launcher started (by its pid)
            self.faults.append(fault)
            last = victim
            log.info("fault %d: SIGKILL %s", len(self.faults), victim)
            if self.on_fault is not None:
                self.on_fault(len(self.faults))
            while time.monotonic() - t_kill < self.cap and not self.stop.is_set():
                if self.launcher.restart_counts()[victim] > before and (service, victim) in self.launcher.alive:
                    fault.recovery_s = round(time.monotonic() - t_kill, 3)
                    break
                if self.launcher.failure is not None:
                    return
                time.sleep(0.02)


def run_faults(launcher: Launcher, episodes: Sequence[tuple[str, str, str]], faults: int, every_s: float,
               max_s: float, seed: int, retry: RetryPolicy, attempt_s: float = 120.0,
               on_progress: Callable[[FaultRun], None] | None = None,
               injector_progress: Callable[[int], None] | None = None) -> FaultRun:
    """Run episodes (cycling through ``episodes``: (task, condition, method)) on seeds ``seed``,
    ``seed + 1``, … while ``faults`` SIGKILLs are injected (see the module docstring); stop when
    they are all injected and recovered and the episode in progress has ended, or after
    ``max_s`` seconds."""
    run = FaultRun()
    t0 = time.monotonic()
    deadline = t0 + max_s
    current = {"id": ""}

    def on_obs(obs: Observation) -> None:
        current["id"] = obs.episode_id

    session = open_session(client_config(launcher.endpoint))
    audit = StepAudit(session, launcher.keys)
    pool = MatcherPool(session, launcher.keys, timeout=attempt_s, retry=retry)
    victims = [s.instance_id for s in launcher.specs]
    injector = FaultInjector(launcher, victims, every_s, faults, deadline, random.Random(seed),
                             current_episode=lambda: current["id"], on_fault=injector_progress)
    run.faults = injector.faults  # the same list: progress sees the faults as they are injected
    try:
        pool.wait_for(1, timeout=60)
        injector.start()
        n = 0
        while time.monotonic() < deadline and launcher.failure is None:
            if injector.done():
                break
            task, condition, method = episodes[n % len(episodes)]
            s = seed + n
            n += 1
            current["id"] = ""
            rec = run_episode(session, launcher.keys, task, condition, s, method, pool=pool, timeout=attempt_s,
                              retry=retry, on_obs=on_obs)
            run.episodes.append(_outcome(audit, current["id"], rec, injector.faults))
            if on_progress is not None:
                on_progress(run)
        injector.stop.set()
        injector.join(timeout=injector.cap + 5)
    finally:
        injector.stop.set()
        run.faults = list(injector.faults)
        run.wall_s = round(time.monotonic() - t0, 2)
        run.restarts = launcher.restart_counts()
        run.failure = launcher.failure
        audit.close()
        pool.close()
        session.close()
    return run


def _outcome(audit: StepAudit, episode_id: str, rec: EpisodeRecord, faults: list[Fault]) -> EpisodeOutcome:
    ended = "sim lost" if rec.sim_lost else "error" if rec.reason.startswith("error") else "completed"
    check = audit.check(episode_id, rec.steps if ended == "completed" else None) if episode_id else None
    return EpisodeOutcome(
        episode_id=episode_id, condition=f"{rec.task}/{rec.condition}/{rec.method}", seed=rec.seed,
        success=rec.success, ended=ended, reason=rec.reason, steps=rec.steps,
        seen=check.seen if check else 0, lost=check.lost if check else 0,
        duplicated=check.duplicated if check else 0, out_of_order=check.out_of_order if check else 0,
        retries=dict(rec.retries), recovery_s=rec.recovery_s,
        faults=sum(1 for f in faults if episode_id and f.episode == episode_id))
