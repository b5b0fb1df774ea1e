"""The gateway's correspondence memory and proposals over real Zenoh: a question about a remembered
object is answered from memory in the next episode, a high-entropy one still goes to the expert
until it had nothing to add (then that same question is answered from memory),
a refused description is forgotten, the memory outlives the gateway, the oracle confirms the
gateway's proposal (made from a real simulator frame), and a corrupt memory file stops the
gateway with its name, untouched."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest

from aba_domain.catalog import labels_in_view
from aba_proto import FeedbackReply, FeedbackRequest
from aba_runtime.clients import query
from aba_runtime.transport import client_config, free_port, hub_config, open_session
from services.expert.__main__ import main as expert_main
from services.expert.gateway import Gateway
from services.expert.memory import CorrespondenceMemory
from services.expert.oracle import OracleExpert, load_correspondences
from services.expert.proposals import Proposer
from services.expert.service import ExpertService

from ..conftest import CKPT
from ..support import wait_alive


def _pencil_question(episode: str, reason: str = "no-description", description: str = "",
                     error: str = "") -> FeedbackRequest:
    """What the robot asks in a pencil episode: the real simulator's cameras and segmentation."""
    from services.sim.env import AbaSimEnv

    env = AbaSimEnv("object-in-cup", "pencil")
    try:
        obs, _ = env.reset(seed=5300)
        names = [env.labels[i] for i in range(len(env.labels))]
        return FeedbackRequest(f"{episode}-{reason}", episode, 0, "object-in-cup", reason, description=description,
                               error=error, images=obs["images"], segmentation=obs["segmentation"], label_names=names,
                               labels=labels_in_view(obs["segmentation"], env.labels))
    finally:
        env.close()


def test_memory_answers_the_next_episode_and_the_expert_still_refines(tmp_path: Path) -> None:
    port = free_port()
    hub = open_session(hub_config(port))
    ep = f"tcp/127.0.0.1:{port}"
    memory_file = tmp_path / "memory.sqlite"
    oracle = OracleExpert(load_correspondences(), confirm_proposals=True)
    svc = ExpertService(client_config(ep), "mem1", "expert-mem", gateway=Gateway(backend=oracle, timeout_s=20.0,
                        memory=CorrespondenceMemory(memory_file), proposer=Proposer(CKPT)))
    client = open_session(client_config(ep))
    q = _pencil_question("e1")
    try:
        svc.start()
        wait_alive(client, svc.keys, "expert")

        def ask(req: FeedbackRequest) -> FeedbackReply:
            return query(client, svc.keys.expert_feedback, req, FeedbackReply, timeout=20.0)

        first = ask(q)  # nothing remembered yet: the oracle, shown the gateway's proposal, confirms it
        assert first.expert == "oracle" and first.proposal == "match pencil with pen" == first.text
        assert oracle.confirmed == 1
        refined = ask(_with(q, "e1", "high-entropy", description=first.text))
        assert refined.expert == "oracle" and refined.text.startswith(first.text + "\n")
        again = ask(_with(q, "e2"))  # the next episode: answered from memory, nobody asked
        assert again.expert == "memory" and again.text == refined.text and again.proposal == ""
        still = ask(_with(q, "e2", "high-entropy", description=again.text))  # the modes still disagree
        assert still.expert == "oracle" and still.text == again.text  # it had nothing to add: settled
        assert svc.gateway.stats["memory_answers"] == 1 and svc.gateway.per_episode == {"e1": 2, "e2": 1}
        [entry] = svc.gateway.memory.entries()  # type: ignore[union-attr]
        assert (entry.task, entry.obj, entry.uses, entry.settled) == ("object-in-cup", "pencil", 1, True)
        # the same question again (the modes still disagree, that description in force): the person's answer
        settled = ask(_with(q, "e2", "high-entropy", description=again.text))
        assert settled.expert == "memory" and settled.text == again.text and svc.gateway.stats["memory_settled"] == 1
        assert ask(_with(q, "e2", "high-entropy", description=first.text)).expert == "oracle"  # not what was settled
        assert svc.gateway.per_episode == {"e1": 2, "e2": 2}
        # the matcher refused the remembered text in e3: forgotten, and the expert is asked
        assert ask(_with(q, "e3")).expert == "memory"
        retry = ask(_with(q, "e3", "unparseable", error="bad-description: unknown ID label"))
        assert retry.expert == "oracle" and svc.gateway.stats["memory_forgotten"] == 1
    finally:
        svc.close()
    # a new gateway on the same file remembers what the last one kept (the re-asked answer)
    svc2 = ExpertService(client_config(ep), "mem2", "expert-mem2", gateway=Gateway(backend=OracleExpert(load_correspondences()),
                         memory=CorrespondenceMemory(memory_file)))
    try:
        svc2.start()
        wait_alive(client, svc2.keys, "expert")
        r = query(client, svc2.keys.expert_feedback, _with(q, "e4"), FeedbackReply, timeout=20.0)
        assert r.expert == "memory" and r.text.startswith("match pencil with pen")
    finally:
        svc2.close()
        client.close()
        hub.close()


def _with(q: FeedbackRequest, episode: str, reason: str = "no-description", description: str = "",
          error: str = "") -> FeedbackRequest:
    return FeedbackRequest(f"{episode}-{reason}", episode, q.step, q.task, reason, description=description,
                           error=error, images=q.images, segmentation=q.segmentation, label_names=q.label_names,
                           labels=q.labels)


def test_corrupt_memory_file_stops_the_gateway_naming_it(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    bad = tmp_path / "memory.sqlite"
    bad.write_bytes(b"\x00garbage" * 100)
    with caplog.at_level(logging.ERROR):
        rc = expert_main(["--memory", str(bad), "--connect", f"tcp/127.0.0.1:{free_port()}", "--no-proposals"])
    assert rc == 1 and str(bad) in caplog.text and "--no-memory" in caplog.text
    assert bad.read_bytes() == b"\x00garbage" * 100
    with pytest.raises(SystemExit) as exc:  # a bad flag is a usage error
        expert_main(["--memory"])
    assert exc.value.code == 2
