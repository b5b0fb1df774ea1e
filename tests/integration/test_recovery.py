"""Recovery in the control loop under the launcher with ``--restart on-failure``: SIGKILL of the
policy, the detector, one of two matcher workers or the expert in the middle of an ABA episode on
an OOD condition (object-in-cup/pencil: the matcher and the expert are used) → the service is
restarted, the episode's queries are retried, and that episode completes with every control step
executed exactly once (audited from the sim's own observation stream); SIGKILL of the sim → that
episode's record says "sim lost" and the next episode succeeds; SIGSTOP of the sim for 4 s → it
is slow, not dead: the episode completes; for 12 s (past the lease) → "sim lost" while its
process runs, the launcher says so, and the same process comes back. Real processes, real Zenoh on
127.0.0.1; every process is ended by its pid, every wait is bounded."""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Iterator

import pytest
import zenoh

from aba.loop.episode import EpisodeRecord
from aba.loop.rollout import run_episode
from aba_lab.chaos.audit import StepAudit
from aba_proto import FeedbackReply, FeedbackRequest, Keys, Observation, decode
from aba_runtime.launcher import Launcher
from aba_runtime.pool import MatcherPool
from aba_runtime.retry import RetryPolicy
from aba_runtime.supervision import RestartPolicy
from aba_runtime.transport import client_config, open_session

from ..conftest import shipped_launcher
from ..support import until

TASK, CONDITION = "object-in-cup", "pencil"
RETRY = RetryPolicy(retry_deadline_s=240.0)  # a restarted policy loads torch and its checkpoint on 2 busy cores
ATTEMPT_S = 150.0  # per query: the first reset of a scene and a cold policy are slow on 2 busy cores



class _Rig:
    """The supervised system, a client session, the pool, and the sim's step audit
    (:class:`aba_lab.chaos.audit.StepAudit`) with a kill hook at a chosen step."""

    def __init__(self, launcher: Launcher) -> None:
        self.launcher = launcher
        self.keys = Keys(launcher.namespace)
        self.session = open_session(client_config(launcher.endpoint))
        self.pool = MatcherPool(self.session, self.keys, timeout=ATTEMPT_S, retry=RETRY)
        self._lock = threading.Lock()
        # (episode-id prefix, at step, instance id, signal); step -1: at the episode's first question
        self._kill: tuple[str, int, str, int] | None = None
        self.killed_at: int | None = None
        self.steps = StepAudit(self.session, self.keys, on_obs=self._on_obs)
        self._subs = [self.session.declare_subscriber(self.keys.expert_log, self._on_expert_log)]

    def _on_expert_log(self, sample: zenoh.Sample) -> None:
        msg = decode(sample.payload.to_bytes(), (FeedbackRequest, FeedbackReply))
        if not isinstance(msg, FeedbackRequest):
            return
        with self._lock:
            kill = self._kill
            if kill is not None and kill[1] < 0 and msg.episode_id.startswith(kill[0]):
                self._kill, self.killed_at = None, msg.step
                self.launcher.kill(kill[2], kill[3])  # while it answers (--slow-ms), a process of this launcher

    def _on_obs(self, obs: Observation) -> None:
        with self._lock:
            kill = self._kill
            if kill is not None and kill[1] >= 0 and obs.episode_id.startswith(kill[0]) and obs.step >= kill[1]:
                self._kill, self.killed_at = None, obs.step
                self.launcher.kill(kill[2], kill[3])  # a process this test's launcher started

    def episode(self, seed: int, kill: str | None = None, at_step: int = 0, sig: int = signal.SIGKILL) -> EpisodeRecord:
        """One ABA episode of ``seed``; ``kill``: send ``sig`` to that instance once the sim
        published ``at_step`` (-1: once the expert got the episode's first question)."""
        self.killed_at = None
        if kill is not None:
            with self._lock:
                self._kill = (f"{TASK}-{CONDITION}-{seed}-", at_step, kill, sig)
        self.pool.wait_for(1, timeout=60)
        rec = run_episode(self.session, self.keys, TASK, CONDITION, seed, "aba", pool=self.pool, timeout=ATTEMPT_S,
                          retry=RETRY)
        if kill is not None:
            assert self.killed_at is not None, f"{kill} was never killed (episode: {rec.reason})"
        return rec

    def audit(self, seed: int, expect: int = 0, timeout: float = 30.0) -> list[int]:
        """The steps the sim published for the (single) episode of ``seed``, in order (first
        waiting, bounded, until ``expect`` have arrived: see :meth:`StepAudit.steps`)."""
        ids = self.steps.episodes(f"{TASK}-{CONDITION}-{seed}-")
        assert len(ids) == 1, ids
        return self.steps.steps(ids[0], expect=expect, timeout=timeout)

    def wait_back(self, instance: str, restarts_before: int) -> None:
        service = instance.rsplit("-", 1)[0]
        until(f"{instance} restarted and back", lambda: self.launcher.restart_counts()[instance] > restarts_before
               and (service, instance) in self.launcher.alive, 120)

    def close(self) -> None:
        self.steps.close()
        for sub in self._subs:
            sub.undeclare()
        self.pool.close()
        self.session.close()


@pytest.fixture(scope="module")
def rig() -> Iterator[_Rig]:
    # each answer takes 1 s: the expert can be killed mid-question
    launcher = shipped_launcher(2, preload=(TASK,), more={"expert": ["--slow-ms", "1000"]},
                                restart=RestartPolicy(mode="on-failure"))
    with launcher:
        launcher.wait_ready(180)
        r = _Rig(launcher)
        try:
            r.pool.wait_for(2, timeout=60)
            yield r
        finally:
            r.close()
        assert launcher.failure is None, launcher.failure


def _completed_once_each(rig: _Rig, seed: int, rec: EpisodeRecord) -> None:
    """The episode ran to its end, and the sim executed every control step exactly once."""
    assert not rec.reason.startswith("error"), rec.reason
    assert rec.steps > 0 and rec.success, rec
    assert rig.audit(seed, expect=rec.steps + 1) == list(range(rec.steps + 1)), \
        "a control step was lost or executed twice"


# mid-chunk steps: chunks execute 4 (on ẑ) or 8 actions from step 0, so a chunk ends on a multiple
# of 4 and step 6 falls inside one (the controller is waiting for the sim when the kill lands);
# the expert: killed while it answers the episode's first question
@pytest.mark.parametrize(("victim", "at_step", "query"), [
    ("policy-0", 6, "policy/"),
    ("detector-0", 6, "detector/score"),
    ("matcher-0", 6, None),
    ("expert-0", -1, "expert/feedback"),
])
def test_a_killed_service_is_restarted_and_the_episode_completes(rig: _Rig, victim: str, at_step: int,
                                                                 query: str | None) -> None:
    seed = 1000 + sorted(["policy-0", "detector-0", "matcher-0", "expert-0"]).index(victim)
    before = rig.launcher.restart_counts()[victim]
    rec = rig.episode(seed, kill=victim, at_step=at_step)
    _completed_once_each(rig, seed, rec)
    if query is not None:  # the episode had to wait for the restarted instance
        retried = {k: v for k, v in rec.retries.items() if k.startswith(query)}
        assert sum(retried.values()) >= 1, rec.retries
        assert rec.recovery_s > 0
    else:  # the pool sent the requests to the other worker meanwhile
        assert rec.interventions > 0
    assert rec.feedback_requests >= 1
    rig.wait_back(victim, before)
    assert rig.launcher.restart_counts()[victim] == before + 1


def test_a_killed_sim_ends_its_episode_as_sim_lost_and_the_next_one_succeeds(rig: _Rig) -> None:
    seed = 1010
    before = rig.launcher.restart_counts()["sim-0"]
    lost = rig.episode(seed, kill="sim-0", at_step=6)
    assert lost.reason.startswith("error: sim lost:"), lost.reason
    assert lost.sim_lost and not lost.success
    steps = rig.audit(seed)
    assert steps == list(range(len(steps))) and steps[-1] >= 6  # no step twice, none skipped, up to the death
    # the next episode's reset waits for the restarted sim, then runs to its end
    nxt = rig.episode(seed + 1)
    _completed_once_each(rig, seed + 1, nxt)
    assert rig.launcher.restart_counts()["sim-0"] == before + 1
    assert not any("token ended while" in e for e in rig.launcher.events), "a dead process was called alive"


def _episode_with_the_sim_stopped(rig: _Rig, seed: int, seconds: float) -> tuple[EpisodeRecord, bool]:
    """An episode whose sim gets SIGSTOP at step 6 and SIGCONT ``seconds`` later; and whether the
    resume came from the timer (the sim is resumed in any case)."""
    resumed: list[bool] = []

    def resume_later() -> None:
        until("the sim stopped", lambda: rig.killed_at is not None, 120)
        time.sleep(seconds)
        rig.launcher.kill("sim-0", signal.SIGCONT)
        resumed.append(True)

    waker = threading.Thread(target=resume_later, daemon=True)
    waker.start()
    try:
        rec = rig.episode(seed, kill="sim-0", at_step=6, sig=signal.SIGSTOP)
    finally:
        waker.join(130)
        rig.launcher.kill("sim-0", signal.SIGCONT)  # never leave it stopped
    return rec, bool(resumed)


def test_a_stalled_sim_is_slow_not_dead(rig: _Rig) -> None:
    """SIGSTOP of the sim mid-chunk for 4 s (well within Zenoh's 10 s lease), then SIGCONT: its
    token holds, the controller waits, and the episode completes with every step once. What ends
    a live sim's token is silence for a whole lease (or its link dropping): the launcher says so
    when it sees that happen to a process that is still running."""
    seed = 1020
    before = rig.launcher.restart_counts()["sim-0"]
    rec, resumed = _episode_with_the_sim_stopped(rig, seed, 4.0)
    assert resumed, "the sim was never resumed"
    _completed_once_each(rig, seed, rec)
    assert not rec.sim_lost and rig.launcher.restart_counts()["sim-0"] == before
    assert not any("token ended while" in e for e in rig.launcher.events), list(rig.launcher.events)


def test_a_sim_silent_for_a_whole_lease_is_taken_for_gone_and_comes_back(rig: _Rig) -> None:
    """SIGSTOP of the sim for 12 s, past Zenoh's 10 s lease: the router ends its session, so its
    token ends while its process still runs: the episode is "sim lost" (a controller cannot tell
    this from a death), the launcher says the process was alive, and after SIGCONT the same
    process reconnects (no restart) and the next episode succeeds. This is what the once-seen
    "sim lost" under heavy load looks like, when a starved sim sent nothing for a lease."""
    seed = 1030
    before = rig.launcher.restart_counts()["sim-0"]
    lost, resumed = _episode_with_the_sim_stopped(rig, seed, 12.0)
    assert resumed, "the sim was never resumed"
    assert lost.sim_lost and lost.reason.startswith("error: sim lost:"), lost.reason
    assert any("sim-0's liveliness token ended while its process" in e for e in rig.launcher.events)
    until("the same sim process live again", lambda: ("sim", "sim-0") in rig.launcher.alive, 60)
    nxt = rig.episode(seed + 1)
    _completed_once_each(rig, seed + 1, nxt)
    assert rig.launcher.restart_counts()["sim-0"] == before
