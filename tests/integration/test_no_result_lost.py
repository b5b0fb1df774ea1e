"""No result lost: `aba rollout` keeps every finished episode whatever fails later (records streamed
to ``--out`` as they finish, ``--json`` complete up to the failure, an exit code and message that say
what failed), and `aba lab eval` keeps its finished records when a worker dies. Real services under the
launcher, real Zenoh on 127.0.0.1; every process is ended by its pid, every wait is bounded."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from aba.records import read_records
from aba_proto import Keys, Observation, decode
from aba_runtime.launcher import Launcher
from aba_runtime.supervision import RestartPolicy
from aba_runtime.transport import client_config, open_session

from ..conftest import ROOT
from ..support import process_gone, until

TASK, CONDITION = "sweep-trash", "paper"


def _lines(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines()] if path.is_file() else []


SHIPPED = {"preload": None, "restart": RestartPolicy()}  # a killed sim comes back


def _rollout(shipped_system: Launcher, out: Path, seed: int, episodes: int) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "aba", "rollout", "--task", TASK, "--condition", CONDITION,
                             "--episodes", str(episodes), "--seed", str(seed), "--json", "--out", str(out),
                             "--connect", shipped_system.endpoint, "--namespace", shipped_system.namespace],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, start_new_session=True)


def _finish(proc: subprocess.Popen[str], timeout: float) -> tuple[str, str]:
    try:
        return proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()  # only the rollout this test started
        proc.communicate(timeout=10)
        pytest.fail(f"aba rollout did not end within {timeout:.0f} s")


def _same_episodes(doc: dict, lines: list[dict]) -> None:
    assert [{k: v for k, v in x.items() if k != "variant"} for x in lines] == doc["episodes"]
    assert all(x["variant"] == "vanilla" for x in lines)


def test_rollout_interrupted_keeps_the_finished_episodes(shipped_system: Launcher, tmp_path: Path) -> None:
    out = tmp_path / "episodes.jsonl"
    until("the sim up", lambda: ("sim", "sim-0") in shipped_system.alive, 60)
    proc = _rollout(shipped_system, out, seed=20, episodes=4)
    try:
        until("a first finished episode", lambda: _lines(out) or proc.poll() is not None, 240)
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        os.kill(proc.pid, signal.SIGTERM)  # the rollout this test started, by its pid
        stdout, stderr = _finish(proc, 90)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 130, stderr[-3000:]
    doc = json.loads(stdout)  # still exactly one JSON document, complete up to the interruption
    n = len(doc["episodes"])
    assert 1 <= n < 4 and doc["planned_episodes"] == 4 and doc["summary"]["episodes"] == n
    assert doc["error"] == f"episode {n + 1} of 4 (seed {20 + n}) did not finish: interrupted"
    assert [e["seed"] for e in doc["episodes"]] == list(range(20, 20 + n))
    assert all(not e["reason"].startswith("error") and e["steps"] > 0 for e in doc["episodes"])
    _same_episodes(doc, _lines(out))
    assert f"{n} finished episode(s) kept in {out}" in stderr


def test_rollout_keeps_finished_episodes_when_the_sim_dies_mid_episode(shipped_system: Launcher, tmp_path: Path) -> None:
    out = tmp_path / "episodes.jsonl"
    keys = Keys(shipped_system.namespace)
    second = f"{TASK}-{CONDITION}-1-"  # episode ids of seed 1
    in_second = threading.Event()
    session = open_session(client_config(shipped_system.endpoint))

    def on_obs(sample) -> None:
        obs = decode(sample.payload.to_bytes(), Observation)
        if obs.episode_id.startswith(second) and obs.step >= 2:
            in_second.set()

    sub = session.declare_subscriber(keys.sim_obs, on_obs)
    until("the sim up", lambda: ("sim", "sim-0") in shipped_system.alive, 60)
    restarts = shipped_system.restart_counts()["sim-0"]
    proc = _rollout(shipped_system, out, seed=0, episodes=3)
    try:
        until("the second episode under way", lambda: in_second.is_set() or proc.poll() is not None, 300)
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        shipped_system.kill("sim-0")  # SIGKILL, mid-episode; the supervisor restarts it
        stdout, stderr = _finish(proc, 300)
    finally:
        sub.undeclare()
        session.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 1, stderr[-3000:]
    doc = json.loads(stdout)
    lines = _lines(out)
    _same_episodes(doc, lines)
    first, killed, third = doc["episodes"]  # every episode has its record, the failed one too
    assert doc["error"] is None and doc["planned_episodes"] == 3
    assert not first["reason"].startswith("error") and first["steps"] > 0 and set(first["subgoals"]) == {"A", "B"}
    assert killed["reason"].startswith("error: sim lost:") and killed["sim_lost"], killed["reason"]
    assert "1 of 3 finished episodes ended on a service error, first seed 1: error: sim lost:" in stderr
    # the supervisor brought the sim back, so the episode after the failed one ran to its end
    assert shipped_system.restart_counts()["sim-0"] == restarts + 1
    assert not third["reason"].startswith("error") and third["steps"] > 0, third["reason"]


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(x) for x in (task / "children").read_text().split()]
        except (FileNotFoundError, ProcessLookupError):
            continue
    return out


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except FileNotFoundError:
        return ""


def test_eval_keeps_finished_records_when_a_worker_dies(tmp_path: Path) -> None:
    """A worker process of `aba lab eval` (its services with it) SIGKILLed after its first record: the
    run stops with exit code 1 saying so, and the records already written stay."""
    out = tmp_path / "eval"
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), OMP_WAIT_POLICY="PASSIVE")
    proc = subprocess.Popen([sys.executable, "-m", "aba", "lab", "eval", "--tasks", TASK, "--conditions", CONDITION,
                             "--methods", "vanilla", "--episodes", "4", "--workers", "1", "--out", str(out),
                             "--ledger", str(tmp_path / "ledger.jsonl")], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    records = out / "records.jsonl"
    try:
        until("a first record", lambda: read_records(records) or proc.poll() is not None, 300)
        assert proc.poll() is None, proc.communicate()[0][-3000:]
        workers = [c for c in _children(proc.pid) if "spawn_main" in _cmdline(c)
                   and any("services." in _cmdline(g) for g in _children(c))]
        assert len(workers) == 1, [(c, _cmdline(c)) for c in _children(proc.pid)]
        services = _children(workers[0])
        os.kill(workers[0], signal.SIGKILL)  # the worker of the `aba lab eval` this test started
        log, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 1, log[-3000:]
    assert "evaluation incomplete: every worker exited" in log and "rerun to resume" in log
    kept = read_records(records)
    assert 1 <= len(kept) < 4
    assert all(r["key"].startswith(f"{TASK}/{CONDITION}/vanilla/") and not r["reason"].startswith("error") for r in kept)
    assert len(records.read_text().splitlines()) == len(kept)  # whole lines only
    until("the dead worker's services gone", lambda: all(process_gone(p) for p in services), 20)
