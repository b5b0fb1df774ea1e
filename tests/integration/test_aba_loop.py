"""The ABA loop through every real service (sim, policy, detector, matcher pool, expert) over Zenoh,
with the shipped checkpoints: an OOD rollout with the oracle expert, a matcher worker killed in the
middle of a request, an expert whose answer does not parse, and an expert that never answers."""

from __future__ import annotations

import itertools
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from aba.loop.rollout import AbaConfig, run_episode
from aba.video import IdFrames
from aba_proto import Keys, MatchRequest
from aba_runtime.clients import ServiceError
from aba_runtime.launcher import Launcher
from aba_runtime.pool import MatcherPool
from aba_runtime.supervision import ProcessSpec, default_specs
from aba_runtime.transport import client_config, free_port, open_session
from services.expert.terminal import MIN_CAMERA_PX

from ..conftest import CKPT, CPUS, shipped_args
from ..support import wait_alive

TASK, CONDITION, SEED = "sweep-trash", "doritos", 1000
MATCHER_ARGS = ("--checkpoints", str(CKPT), "--preload", TASK)


def _launch(specs: list[ProcessSpec]) -> Launcher:
    return Launcher(namespace=f"t{uuid.uuid4().hex[:10]}", port=free_port(), specs=specs, cpus=CPUS)


def _specs(matchers: int = 1, expert: tuple[str, ...] | None = ()) -> list[ProcessSpec]:
    specs = default_specs(matchers, shipped_args((TASK,), expert=list(expert or ())))
    return [s for s in specs if not (expert is None and s.service == "expert")]


def _run(launcher: Launcher, **kw) -> tuple:
    session = open_session(client_config(launcher.endpoint))
    keys = Keys(launcher.namespace)
    pool = MatcherPool(session, keys)
    try:
        pool.wait_for(1, timeout=30)
        rec = run_episode(session, keys, TASK, CONDITION, SEED, "aba", pool=pool, timeout=30, **kw)
        return rec, pool
    finally:
        pool.close()
        session.close()


def test_ood_rollout_with_the_oracle_expert() -> None:
    events: list[bool | None] = []  # a chunk (its OOD flag), or None for an observation
    with _launch(_specs()) as launcher:
        launcher.wait_ready(90)
        rec, _ = _run(launcher, on_chunk=lambda info: events.append(info.ood), on_obs=lambda _o: events.append(None))
    assert rec.reason.startswith("error") is False, rec.reason
    # execution horizons: a chunk acted on ẑ runs execute_intervened actions, a nominal one the
    # policy's Ta (8) — counted as the observations the sim sent back before the next chunk
    config = AbaConfig()
    starts = [i for i, e in enumerate(events) if e is not None]
    ran = [(events[i], sum(1 for e in events[i + 1: j] if e is None)) for i, j in itertools.pairwise(starts)]
    assert ran and {n for ood, n in ran if ood} == {config.execute_intervened}
    assert {n for ood, n in ran if not ood} <= {8}
    assert rec.ood_chunks > 0 and rec.interventions == rec.ood_chunks
    assert rec.feedback_requests >= 1 and rec.descriptions[0]["text"].startswith("match doritos with m&ms")
    assert rec.feedback_requests / rec.steps <= 0.10
    assert rec.success, rec


def test_matcher_worker_killed_mid_request_is_retried_and_the_episode_completes() -> None:
    specs = [s for s in _specs() if s.service != "matcher"]
    specs += [ProcessSpec("matcher", "matcher-0", MATCHER_ARGS),
              ProcessSpec("matcher", "matcher-1", (*MATCHER_ARGS, "--slow-ms", "3000"))]  # slow: easy to catch mid-request
    killed = threading.Event()
    with _launch(specs) as launcher:
        launcher.wait_ready(90)
        session = open_session(client_config(launcher.endpoint))
        keys = Keys(launcher.namespace)
        pool = MatcherPool(session, keys)

        def killer() -> None:
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                if pool.inflight.get("matcher-1", 0) > 0:
                    time.sleep(0.3)
                    launcher.kill("matcher-1")
                    killed.set()
                    return
                time.sleep(0.02)

        try:
            pool.wait_for(2, timeout=30)
            t = threading.Thread(target=killer, daemon=True)
            t.start()
            rec = run_episode(session, keys, TASK, CONDITION, SEED, "aba", pool=pool, timeout=30)
            t.join(5)
            assert killed.is_set(), "the slow worker never got a request"
            assert launcher.procs["matcher-1"].wait(5) is not None
            assert not rec.reason.startswith("error"), rec.reason
            assert rec.matcher_retries >= 1 and pool.served.get("matcher-0", 0) >= 1
            assert rec.steps > 0 and rec.subgoals  # the episode ran to its end
            assert pool.workers() == ["matcher-0"]  # the dead worker's token is gone
        finally:
            pool.close()
            session.close()


def test_unparseable_expert_text_is_sent_back_and_rephrased(tmp_path: Path) -> None:
    f = tmp_path / "expert.toml"
    f.write_text('[objects.doritos]\ntask = "sweep-trash"\ncorresponds_to = "m&ms"\n'
                 'say = ["match doritos with cheetos", "match doritos with m&ms"]\n')
    with _launch(_specs(expert=("--expert-file", str(f)))) as launcher:
        launcher.wait_ready(90)
        rec, _ = _run(launcher)
    assert rec.parse_errors >= 1
    bad = rec.descriptions[0]
    assert bad["text"] == "match doritos with cheetos" and "cheetos" in bad["error"]
    assert any(d["text"] == "match doritos with m&ms" and not d["error"] for d in rec.descriptions)
    assert not rec.reason.startswith("error") and rec.success, rec


def test_expert_that_never_answers_times_out_to_the_fallback(tmp_path: Path) -> None:
    with _launch(_specs(expert=None)) as launcher:
        launcher.wait_ready(90)
        # a real person at `aba expert` who never types: the gateway times out after 1 s
        human = subprocess.Popen([sys.executable, "-m", "aba", "expert", "--connect", launcher.endpoint,
                                  "--namespace", launcher.namespace, "--timeout", "1"],
                                 stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp_path)
        try:
            session = open_session(client_config(launcher.endpoint))
            try:
                wait_alive(session, Keys(launcher.namespace), "expert")  # the terminal expert came up
            finally:
                session.close()
            frames = IdFrames(CKPT / TASK, TASK)  # the retrieved ID frames go with each question
            rec, _ = _run(launcher, config=AbaConfig(max_refinements=0), id_frames=frames.frame)
        finally:
            human.terminate()
            try:
                human.wait(10)
            except subprocess.TimeoutExpired:
                human.kill()
                raise
    assert rec.expert_timeouts >= 1 and all(d["timed_out"] for d in rec.descriptions)
    assert rec.descriptions[0]["text"] == "pass"  # the documented fallback with no description yet
    assert not rec.reason.startswith("error"), rec.reason
    # what the person was shown: the two cameras (each >= MIN_CAMERA_PX tall) over the top-M (5)
    # retrieved ID frames at half that height
    sheets = sorted((tmp_path / "expert_view").glob("*.png"))
    assert sheets, "the terminal expert wrote no image sheet"
    h, w = iio.imread(sheets[0]).shape[:2]
    assert h >= MIN_CAMERA_PX + MIN_CAMERA_PX // 2
    assert w >= max(2 * MIN_CAMERA_PX, AbaConfig().top_m * MIN_CAMERA_PX // 2)


def test_bad_match_requests_get_clear_errors_and_the_worker_goes_on() -> None:
    specs = [s for s in _specs() if s.service in ("matcher",)]
    with _launch(specs) as launcher:
        launcher.wait_ready(90)
        session = open_session(client_config(launcher.endpoint))
        pool = MatcherPool(session, Keys(launcher.namespace))
        try:
            pool.wait_for(1, timeout=30)
            img = np.zeros((96, 96, 3), np.uint8)
            seg = np.zeros((96, 96), np.uint8)
            base = dict(request_id="r", episode_id="e", step=0, task=TASK, proprio=np.zeros(10, np.float32))
            cases = {
                "bad-description": MatchRequest(**base, description="doritos are like m&ms",
                                                images={"front": img, "wrist": img}, segmentation={"front": seg, "wrist": seg}),
                "bad-request": MatchRequest(**base, description="match doritos with m&ms",
                                            images={"front": img, "wrist": np.zeros((64, 64, 3), np.uint8)},
                                            segmentation={"front": seg, "wrist": np.zeros((64, 64), np.uint8)}),
                "unknown-task": MatchRequest(**{**base, "task": "juggling"}, description="pass",
                                             images={"front": img}, segmentation={"front": seg}),
            }
            for code, req in cases.items():
                with pytest.raises(ServiceError) as err:
                    pool.match(req)
                assert err.value.code == code, (code, err.value)
            ok = pool.match(MatchRequest(**base, description="match doritos with m&ms",
                                         images={"front": img, "wrist": img}, segmentation={"front": seg, "wrist": seg}))
            assert len(ok.traj_ids) > 0 and ok.z_hat is not None and ok.z_hat.shape[0] == 2
            assert pool.retries == 0  # refusals are not retried
        finally:
            pool.close()
            session.close()


def test_empty_candidate_set_relaxes_by_default_and_errors_when_asked() -> None:
    specs = [ProcessSpec("matcher", "matcher-relax", (*MATCHER_ARGS, "--lambda-q", "0.0001")),
             ProcessSpec("matcher", "matcher-strict", (*MATCHER_ARGS, "--lambda-q", "0.0001", "--on-empty", "error"))]
    with _launch(specs) as launcher:
        launcher.wait_ready(90)
        session = open_session(client_config(launcher.endpoint))
        keys = Keys(launcher.namespace)
        try:
            from aba_proto import MatchReply
            from aba_runtime.clients import query

            img, seg = np.zeros((96, 96, 3), np.uint8), np.zeros((96, 96), np.uint8)
            far = np.array([5, 5, 5, 1, 0, 0, 0, 1, 0, 0.04], np.float32)  # 5 m away from every ID pose
            req = MatchRequest("r", "e", 0, TASK, "match doritos with m&ms", proprio=far,
                               images={"front": img, "wrist": img}, segmentation={"front": seg, "wrist": seg})
            reply = query(session, keys.matcher_match("matcher-relax"), req, MatchReply)
            assert reply.relaxed and len(reply.traj_ids) > 0  # every trajectory's nearest row, flagged
            with pytest.raises(ServiceError) as err:
                query(session, keys.matcher_match("matcher-strict"), req, MatchReply)
            assert err.value.code == "no-candidates" and "λ_q" in str(err.value)
        finally:
            session.close()
