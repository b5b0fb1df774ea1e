"""Expert gateway: the oracle's answers, correspondence files, the terminal prompt, and the
service over real Zenoh (answers, per-episode counts, timeout fallback)."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest

from aba.runtime.clients import query
from aba.runtime.transport import client_config, free_port, hub_config, open_session
from aba_proto import FeedbackReply, FeedbackRequest
from aba_proto.language import parse
from services.expert.oracle import ExpertFileError, OracleExpert, load_correspondences
from services.expert.service import ExpertService
from services.expert.terminal import TerminalExpert

OOD_LABELS = {"sweep-trash": ["doritos", "crumpled napkin", "thumb tacks"], "object-in-cup": ["pencil", "battery", "jenga block"]}


def _req(task: str, labels: list[str], step: int = 0, episode: str = "ep", error: str = "", description: str = "") -> FeedbackRequest:
    return FeedbackRequest(f"r{step}", episode, step, task, reason="ood", labels=labels, error=error,
                           description=description, images={"front": np.zeros((8, 8, 3), np.uint8)})


@pytest.mark.parametrize(("task", "label"), [(t, lbl) for t, ls in OOD_LABELS.items() for lbl in ls])
def test_builtin_oracle_covers_every_ood_object(task: str, label: str) -> None:
    oracle = OracleExpert(load_correspondences())
    corr = parse(oracle.answer(_req(task, ["table", "robot", label])))
    entry = load_correspondences().objects[label]
    assert corr.pairs[0] == (label, entry.corresponds_to)


def test_oracle_refines_cumulatively_and_per_episode() -> None:
    oracle = OracleExpert(load_correspondences())
    first = oracle.answer(_req("object-in-cup", ["pencil"], step=3))
    second = oracle.answer(_req("object-in-cup", ["pencil"], step=4))
    assert first == "match pencil with pen" and second.startswith(first + "\n") and len(parse(second)) > 1
    assert oracle.answer(_req("object-in-cup", ["pencil"], episode="other")) == first  # a new episode starts afresh
    # a refused answer is rephrased: the next line on its own (here the third request → the last line)
    lines = load_correspondences().objects["pencil"].say
    assert oracle.answer(_req("object-in-cup", ["pencil"], step=5, error="did not parse")) == lines[-1]


def test_oracle_identity_for_id_objects_and_pass_for_nothing_known() -> None:
    oracle = OracleExpert(load_correspondences())
    assert oracle.answer(_req("object-in-cup", ["table", "pen"])) == "match pen with pen"
    assert oracle.answer(_req("sweep-trash", ["table"])) == "pass"
    assert oracle.answer(_req("sweep-trash", ["pencil"])) == "pass"  # an entry of the other task does not apply


def test_user_file_adds_an_object_with_phases(tmp_path: Path) -> None:
    f = tmp_path / "mine.yaml"
    f.write_text("objects:\n  cork:\n    task: object-in-cup\n    corresponds_to: marker\n"
                 "    say: [match cork with marker]\n    phase:\n      - from_step: 40\n"
                 "        say: [align top of cork with marker]\n")
    oracle = OracleExpert(load_correspondences([f]))
    assert oracle.answer(_req("object-in-cup", ["cork"], step=10)) == "match cork with marker"
    assert oracle.answer(_req("object-in-cup", ["cork"], step=45)) == "align top of cork with marker"


@pytest.mark.parametrize(("text", "fragment"), [
    ("objects:\n  cork:\n    task: object-in-cup\n    say: [match cork with marker]\n", "corresponds_to"),
    ("objects:\n  cork:\n    task: x\n    corresponds_to: marker\n    say: [teleport the cork]\n", "does not parse"),
    ("objects:\n  cork:\n    task: x\n    corresponds_to: m\n    say: [pass]\n    colour: red\n", "unknown field"),
    ("oops: 1\n", "top-level"),
])
def test_bad_correspondence_files_name_file_entry_and_field(tmp_path: Path, text: str, fragment: str) -> None:
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    with pytest.raises(ExpertFileError, match=fragment) as info:
        load_correspondences([f])
    assert str(f) in str(info.value)


def test_terminal_expert_asks_again_after_unparseable_text(tmp_path: Path) -> None:
    answers = iter(["sweep the doritos down please", "match doritos with m&ms"])
    said: list[str] = []
    expert = TerminalExpert(view_dir=tmp_path, ask=lambda _p: next(answers), say=said.append)
    assert expert.answer(_req("sweep-trash", ["doritos"], step=7)) == "match doritos with m&ms"
    assert any("match <ood label> with <id label>" in s for s in said)  # the grammar was shown
    assert (tmp_path / "ep-7.png").is_file()


class _SlowExpert:
    name = "slow"

    def __init__(self) -> None:
        self.release = threading.Event()

    def answer(self, req: FeedbackRequest) -> str:
        self.release.wait(10)
        return "match pencil with pen"


@pytest.mark.integration
def test_service_answers_counts_and_falls_back_on_timeout() -> None:
    port = free_port()
    hub = open_session(hub_config(port))
    ep = f"tcp/127.0.0.1:{port}"
    oracle_svc = ExpertService(client_config(ep), "tx1", "expert-oracle", timeout_s=5.0)
    slow = _SlowExpert()
    slow_svc = ExpertService(client_config(ep), "tx2", "expert-slow", backend=slow, timeout_s=0.5)
    client = open_session(client_config(ep))
    try:
        oracle_svc.start()
        slow_svc.start()
        r = query(client, oracle_svc.keys.expert_feedback, _req("sweep-trash", ["doritos"], episode="e1"), FeedbackReply)
        assert r.text == "match doritos with m&ms" and not r.timed_out and r.expert == "oracle"
        query(client, oracle_svc.keys.expert_feedback, _req("sweep-trash", ["doritos"], step=1, episode="e1"), FeedbackReply)
        assert oracle_svc.per_episode["e1"] == 2
        r = query(client, slow_svc.keys.expert_feedback,
                  _req("object-in-cup", ["pencil"], description="match pencil with pen"), FeedbackReply)
        assert r.timed_out and r.text == "match pencil with pen"  # the description in force is kept
        r = query(client, slow_svc.keys.expert_feedback, _req("object-in-cup", ["pencil"], step=2), FeedbackReply)
        assert r.timed_out and r.text == "pass"
        assert slow_svc.stats["timeouts"] == 2
    finally:
        slow.release.set()
        for s in (oracle_svc, slow_svc):
            s.close()
        client.close()
        hub.close()
