"""The matcher pool passes over a worker that stopped answering while its liveliness token is
still up (a partitioned host: the router notices the silence only after a lease), and accounts for
every request. Real Zenoh sessions on 127.0.0.1; the two workers are stand-ins (a queryable that
answers, one that holds every query unanswered), since what is tested is the pool around them."""

from __future__ import annotations

import threading
import time
import uuid

import numpy as np

from aba_proto import Keys, MatchReply, MatchRequest, decode
from aba_proto.messages import PROPRIO_DIM
from aba_runtime.pool import MatcherPool
from aba_runtime.retry import RetryPolicy
from aba_runtime.transport import client_config, free_port, hub_config, open_session, tcp_endpoint


def _request(i: int) -> MatchRequest:
    return MatchRequest(request_id=f"r{i}", episode_id="ep", step=i, task="object-in-cup", description="",
                        proprio=np.zeros(PROPRIO_DIM, np.float32), images={"front": np.zeros((4, 4, 3), np.uint8)},
                        method="policy-embed",
                        z=np.zeros(4, np.float32))


def test_a_silent_worker_is_passed_over_until_it_rejoins_and_nothing_is_lost() -> None:
    port = free_port()
    ep, keys = tcp_endpoint("127.0.0.1", port), Keys(f"t{uuid.uuid4().hex[:10]}")
    hub = open_session(hub_config(port))
    good, silent, caller = (open_session(client_config(ep)) for _ in range(3))
    held: list = []  # the silent worker's queries, never answered (dropped at the end)
    answered_ids: list[str] = []
    lock = threading.Lock()

    def answer(query) -> None:
        req = decode(query.payload.to_bytes(), MatchRequest)
        with lock:
            answered_ids.append(req.request_id)
        empty = np.zeros(0, np.int32)
        query.reply(query.key_expr, MatchReply(request_id=req.request_id, worker_id="m-good", traj_ids=empty,
                                               steps=empty, scores=empty.astype(np.float32), mode_labels=empty,
                                               proprio_dist=empty.astype(np.float32)).encode())

    decls = [good.declare_queryable(keys.matcher_match("m-good"), answer),
             silent.declare_queryable(keys.matcher_match("m-silent"), held.append),
             good.liveliness().declare_token(keys.alive("matcher", "m-good"))]
    silent_token = silent.liveliness().declare_token(keys.alive("matcher", "m-silent"))
    # 5 s: the silent worker costs that once; a good reply stalled by a busy machine is not taken for silence
    pool = MatcherPool(caller, keys, timeout=5.0, eject_s=600.0, retry=RetryPolicy(retry_deadline_s=30.0))
    try:
        assert pool.wait_for(2, timeout=10) == ["m-good", "m-silent"]
        replies = [pool.match(_request(i)) for i in range(8)]
        assert [r.request_id for r in replies] == [f"r{i}" for i in range(8)]  # each answered, to itself
        acc = pool.accounting()
        assert acc["requests"] == acc["answered"] == 8 and acc["failed"] == 0 and acc["in_progress"] == 0
        # the silent worker was tried once, timed out, and was passed over from then on
        assert acc["sent"].get("m-silent") == 1 and acc["unanswered"] == {"m-silent": 1}, acc
        assert acc["ejections"] == {"m-silent": 1} and pool.ejected() == ["m-silent"]
        assert acc["answered_by"] == {"m-good": 8} and sorted(answered_ids) == sorted(f"r{i}" for i in range(8))
        assert acc["sent"]["m-good"] == len(answered_ids) == 8  # nothing answered twice

        # the worker's token goes and comes back (the partition healed, it rejoined): requests again
        silent_token.undeclare()
        deadline = time.monotonic() + 10
        while "m-silent" in pool.workers() and time.monotonic() < deadline:
            time.sleep(0.05)
        silent_token = silent.liveliness().declare_token(keys.alive("matcher", "m-silent"))
        pool.wait_for(2, timeout=10)
        assert pool.ejected() == []
        assert [c[1:] for c in pool.token_changes if c[1] == "m-silent"][-2:] == [("m-silent", "delete"),
                                                                                   ("m-silent", "put")]

        # with the only other worker gone, an ejected worker is still tried (a lone pool retries it)
        for d in decls:
            d.undeclare()
        decls = []
        deadline = time.monotonic() + 10
        while "m-good" in pool.workers() and time.monotonic() < deadline:
            time.sleep(0.05)
        lone = MatcherPool(caller, keys, timeout=0.5, attempts=2, retry=RetryPolicy(retry_deadline_s=5.0))
        try:
            lone.wait_for(1, timeout=10)
            try:
                lone.match(_request(99))
            except Exception as exc:  # it does not answer: the request fails, counted once
                assert "after 2 attempts" in str(exc), exc
            acc = lone.accounting()
            assert acc["sent"] == {"m-silent": 2} and acc["failed"] == 1 and acc["answered"] == 0, acc
        finally:
            lone.close()
    finally:
        pool.close()
        for d in decls:
            d.undeclare()
        silent_token.undeclare()
        held.clear()
        for s in (caller, silent, good, hub):
            s.close()
