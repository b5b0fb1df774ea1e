"""Expert gateway: the oracle's answers, correspondence files, the terminal prompt, and the
service over real Zenoh (answers, per-episode counts, timeout fallback)."""

from __future__ import annotations

import threading

from aba_proto import FeedbackReply, FeedbackRequest
from aba_runtime.clients import query
from aba_runtime.transport import client_config, free_port, hub_config, open_session
from services.expert.gateway import Gateway
from services.expert.service import ExpertService

from ..support import feedback_request, wait_alive


class _SlowExpert:
    name = "slow"

    def __init__(self) -> None:
        self.release = threading.Event()

    def answer(self, req: FeedbackRequest) -> str:
        self.release.wait(10)
        return "match pencil with pen"


def test_service_answers_counts_and_falls_back_on_timeout() -> None:
    port = free_port()
    hub = open_session(hub_config(port))
    ep = f"tcp/127.0.0.1:{port}"
    oracle_svc = ExpertService(client_config(ep), "tx1", "expert-oracle", gateway=Gateway(timeout_s=5.0))
    slow = _SlowExpert()
    slow_svc = ExpertService(client_config(ep), "tx2", "expert-slow", gateway=Gateway(backend=slow, timeout_s=0.5))
    client = open_session(client_config(ep))
    try:
        oracle_svc.start()
        slow_svc.start()
        wait_alive(client, oracle_svc.keys, "expert")
        wait_alive(client, slow_svc.keys, "expert")
        r = query(client, oracle_svc.keys.expert_feedback, feedback_request("sweep-trash", ["doritos"], episode="e1"), FeedbackReply)
        assert r.text == "match doritos with m&ms" and not r.timed_out and r.expert == "oracle"
        query(client, oracle_svc.keys.expert_feedback, feedback_request("sweep-trash", ["doritos"], step=1, episode="e1"), FeedbackReply)
        assert oracle_svc.gateway.per_episode["e1"] == 2
        r = query(client, slow_svc.keys.expert_feedback,
                  feedback_request("object-in-cup", ["pencil"], description="match pencil with pen"), FeedbackReply)
        assert r.timed_out and r.text == "match pencil with pen"  # the description in force is kept
        r = query(client, slow_svc.keys.expert_feedback, feedback_request("object-in-cup", ["pencil"], step=2), FeedbackReply)
        assert r.timed_out and r.text == "pass"
        assert slow_svc.gateway.stats["timeouts"] == 2
    finally:
        slow.release.set()
        for s in (oracle_svc, slow_svc):
            s.close()
        client.close()
        hub.close()
