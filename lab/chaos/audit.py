"""The sim's own step sequence as the audit of a run: was any control step lost or executed twice?

:class:`StepAudit` subscribes to ``sim/obs`` on a session of its own choosing and keeps, per
episode id, the step numbers the sim published, in arrival order (one observation per executed
control step, plus the reset's step 0). An episode that ran to its end must show exactly
``0 … steps``; one that ended early (the sim died) must show ``0 … k`` for some k: no step twice,
none skipped. ``sim/obs`` is a ``block`` key (late, never dropped), but the subscriber's callback
runs on a thread of its own, so :meth:`StepAudit.steps` can first wait, bounded, for the count
the controller saw.
"""

from __future__ import annotations

import itertools
import threading
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from aba_proto import Keys, Observation, decode
from aba_proto.codec import ProtocolError


@dataclass(frozen=True)
class StepCheck:
    """What the audit found for one episode: steps the sim published (``seen``), how many were
    expected and missing (``lost``), published more than once (``duplicated``), out of order."""

    episode_id: str
    seen: int
    lost: int
    duplicated: int
    out_of_order: int

    @property
    def clean(self) -> bool:
        return self.lost == 0 and self.duplicated == 0 and self.out_of_order == 0


def check_steps(episode_id: str, steps: list[int], last: int | None) -> StepCheck:
    """Audit one episode's published steps. ``last``: the final step of an episode that ran to its
    end (its record's ``steps``); None for one that ended early, whose steps must be a gapless
    prefix ``0 … max``."""
    top = last if last is not None else (max(steps) if steps else -1)
    expected = set(range(top + 1))
    lost = len(expected - set(steps))
    duplicated = len(steps) - len(set(steps))
    out_of_order = sum(1 for a, b in itertools.pairwise(steps) if b <= a)
    return StepCheck(episode_id, len(steps), lost, duplicated, out_of_order)


class StepAudit:
    """Every ``(episode id, step)`` the sim publishes, in order. ``on_obs`` (optional) sees each
    observation on the subscriber's thread, after it is recorded (a test's fault hook)."""

    def __init__(self, session: zenoh.Session, keys: Keys,
                 on_obs: Callable[[Observation], None] | None = None) -> None:
        self._steps: dict[str, list[int]] = defaultdict(list)
        self._lock = threading.Lock()
        self._on_obs = on_obs
        self.undecodable = 0
        self._sub = session.declare_subscriber(keys.sim_obs, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            obs = decode(sample.payload.to_bytes(), Observation)
        except ProtocolError:
            self.undecodable += 1
            return
        with self._lock:
            self._steps[obs.episode_id].append(obs.step)
        if self._on_obs is not None:
            self._on_obs(obs)

    def episodes(self, prefix: str = "") -> list[str]:
        """The episode ids seen so far that start with ``prefix``."""
        with self._lock:
            return [e for e in self._steps if e.startswith(prefix)]

    def steps(self, episode_id: str, expect: int = 0, timeout: float = 30.0) -> list[int]:
        """The steps published for ``episode_id``, in order; first waits (≤ ``timeout`` s) until at
        least ``expect`` have arrived."""
        deadline = time.monotonic() + timeout
        while True:
            with self._lock:
                got = list(self._steps.get(episode_id, ()))
            if len(got) >= expect or time.monotonic() >= deadline:
                return got
            time.sleep(0.05)

    def check(self, episode_id: str, last: int | None, timeout: float = 30.0) -> StepCheck:
        """:func:`check_steps` on ``episode_id`` once its observations are in (see :meth:`steps`)."""
        return check_steps(episode_id, self.steps(episode_id, expect=0 if last is None else last + 1,
                                                  timeout=timeout), last)

    def forget(self, episode_id: str) -> None:
        with self._lock:
            self._steps.pop(episode_id, None)

    def close(self) -> None:
        self._sub.undeclare()
