"""The launcher's restart policy: which exits restart, the back-off, its reset, the crash-loop bound."""

from __future__ import annotations

import signal

import pytest

from aba_runtime.supervision import NoRestart, RestartHistory, RestartPolicy, describe_exit


def test_which_exits_restart() -> None:
    never, on_failure, always = (RestartPolicy(mode=m) for m in ("never", "on-failure", "always"))
    for rc in (0, 1, 2, -signal.SIGKILL, -signal.SIGTERM):
        assert not never.restarts(rc)
        assert always.restarts(rc)
        assert on_failure.restarts(rc) == (rc != 0)


def test_backoff_doubles_to_its_bound() -> None:
    p = RestartPolicy(backoff_s=0.5, max_backoff_s=10.0)
    assert [p.backoff(n) for n in range(1, 8)] == [0.5, 1.0, 2.0, 4.0, 8.0, 10.0, 10.0]
    assert p.backoff(10_000) == 10.0  # no overflow however long the streak


def test_history_backs_off_resets_after_a_long_run_and_gives_up_on_a_crash_loop() -> None:
    h = RestartHistory(RestartPolicy(backoff_s=0.5, max_backoff_s=4.0, reset_after_s=30.0, max_restarts=4,
                                     window_s=60.0))
    # quick failures: the wait doubles
    assert [h.on_exit(1, uptime_s=1.0, now=t) for t in (0.0, 2.0, 5.0)] == [0.5, 1.0, 2.0]
    # a run that lasted reset_after_s starts over from the first back-off
    assert h.on_exit(-signal.SIGKILL, uptime_s=45.0, now=50.0) == 0.5
    assert h.count == 4
    # a fifth restart within 60 s of the second is one too many
    with pytest.raises(NoRestart, match=r"crash loop: 4 restarts within 60 s \(--max-restarts 4\)"):
        h.on_exit(1, uptime_s=1.0, now=52.0)
    assert h.count == 4


def test_old_restarts_leave_the_window() -> None:
    h = RestartHistory(RestartPolicy(max_restarts=2, window_s=10.0))
    h.on_exit(1, 1.0, now=0.0)
    h.on_exit(1, 1.0, now=5.0)
    with pytest.raises(NoRestart):
        h.on_exit(1, 1.0, now=9.0)
    assert h.on_exit(1, 1.0, now=16.0) > 0  # those at t = 0 and 5 are more than 10 s old by now
    assert list(h.recent) == [16.0] and h.count == 3


def test_policy_refusals_say_why() -> None:
    with pytest.raises(NoRestart, match=r"not restarted \(--restart never\)"):
        RestartHistory(RestartPolicy(mode="never")).on_exit(-9, 5.0, 0.0)
    with pytest.raises(NoRestart, match=r"--restart on-failure"):
        RestartHistory(RestartPolicy()).on_exit(0, 5.0, 0.0)


@pytest.mark.parametrize("kwargs, field", [
    ({"mode": "sometimes"}, "mode"),
    ({"backoff_s": 0.0}, "backoff_s"),
    ({"max_restarts": -1}, "max_restarts"),
    ({"window_s": 0.0}, "window_s"),
    ({"backoff_s": 5.0, "max_backoff_s": 1.0}, "max_backoff_s"),
])
def test_bad_policies_are_refused_naming_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=f"RestartPolicy.{field}"):
        RestartPolicy(**kwargs)


def test_describe_exit() -> None:
    assert describe_exit(3) == "exit code 3"
    assert describe_exit(-signal.SIGKILL) == "killed by SIGKILL"
