"""Back-pressure: a burst of concurrent queries to a service with a small bound (``--workers 1
--max-queued 2``) gets, for every query, an answer or an explicit ``busy`` error reply — none is
dropped, none queues without bound — and callers that retry busy replies all get their answers.
Real policy service under the launcher, real Zenoh on 127.0.0.1; every wait is bounded."""

from __future__ import annotations

import time
import uuid
from collections import Counter
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from aba_proto import Keys, ServiceStatus
from aba_runtime.clients import PolicyClient, ServiceError, query
from aba_runtime.launcher import Launcher
from aba_runtime.retry import Retrier, RetryPolicy
from aba_runtime.supervision import ProcessSpec, RestartPolicy
from aba_runtime.transport import client_config, free_port, open_session

from ..conftest import CKPT, CPUS

TASK = "sweep-trash"
BURST = 12
SLOTS = 3  # --workers 1 --max-queued 2


def _status(session, keys: Keys) -> ServiceStatus:
    return query(session, keys.status("policy", "policy-0"), None, ServiceStatus, timeout=10)  # type: ignore[return-value]


def _drained(session, keys: Keys) -> None:
    """Every slot free again (the slot of a query is released just after its reply went out)."""
    deadline = time.monotonic() + 30
    while _status(session, keys).stats["queries_pending"] != 0:
        assert time.monotonic() < deadline, "queries still pending 30 s after the burst"
        time.sleep(0.2)


def test_a_burst_gets_answers_or_busy_and_retrying_callers_all_get_answers() -> None:
    spec = ProcessSpec("policy", "policy-0", ("--checkpoints", str(CKPT), "--workers", "1", "--max-queued", "2"))
    launcher = Launcher(namespace=f"t{uuid.uuid4().hex[:10]}", port=free_port(), specs=[spec], cpus=CPUS,
                        restart=RestartPolicy(mode="never"))
    with launcher:
        launcher.wait_ready(120)
        session = open_session(client_config(launcher.endpoint))
        keys = Keys(launcher.namespace)
        try:
            plain = PolicyClient(session, keys, TASK, timeout=120)
            z = np.zeros((8, 2, 138), np.float32)  # 8 histories per query: each takes a while on one thread
            plain.act_from_embeddings(z[:1])  # the checkpoint is loaded before the burst

            def once(i: int) -> str:
                try:
                    reply = plain.act_from_embeddings(z, seed=i)
                except ServiceError as exc:
                    return exc.code
                assert reply.actions.shape[0] == 8
                return "ok"

            with ThreadPoolExecutor(BURST) as ex:
                outcomes = Counter(ex.map(once, range(BURST)))
            # every query has exactly one outcome: an answer or an explicit busy reply
            assert sum(outcomes.values()) == BURST and set(outcomes) <= {"ok", "busy"}, outcomes
            assert outcomes["busy"] >= 1 and outcomes["ok"] >= 1, outcomes
            st = _status(session, keys)
            assert st.stats["busy"] == outcomes["busy"] and st.stats["busy:act_from_embeddings"] == outcomes["busy"]
            assert st.stats["queries_limit"] == SLOTS
            _drained(session, keys)
            # callers that retry a busy reply (after a back-off) all get their answers
            retrier = Retrier(RetryPolicy(retry_deadline_s=120, retry_backoff_s=0.1, retry_max_backoff_s=1.0))
            patient = PolicyClient(session, keys, TASK, timeout=120, retrier=retrier)
            with ThreadPoolExecutor(BURST) as ex:
                replies = list(ex.map(lambda i: patient.act_from_embeddings(z, seed=i), range(BURST)))
            assert len(replies) == BURST and all(r.actions.shape[0] == 8 for r in replies)
            assert retrier.snapshot().get("policy/act_from_embeddings", 0) >= 1
            # the service is still there and its queue drained
            _drained(session, keys)
            assert launcher.procs["policy-0"].poll() is None
        finally:
            session.close()
