"""Expert gateway: the oracle's answers, correspondence files, the terminal prompt, and the
service over real Zenoh (answers, per-episode counts, timeout fallback)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from aba_proto.language import parse
from services.expert.oracle import ExpertFileError, OracleExpert, load_correspondences
from services.expert.terminal import TerminalExpert

from ..support import OOD_LABELS, feedback_request


@pytest.mark.parametrize(("task", "label"), [(t, lbl) for t, ls in OOD_LABELS.items() for lbl in ls])
def test_builtin_oracle_covers_every_ood_object(task: str, label: str) -> None:
    oracle = OracleExpert(load_correspondences())
    corr = parse(oracle.answer(feedback_request(task, ["table", "robot", label])))
    entry = load_correspondences().objects[label]
    assert corr.pairs[0] == (label, entry.corresponds_to)


def test_oracle_refines_cumulatively_and_per_episode() -> None:
    oracle = OracleExpert(load_correspondences())
    first = oracle.answer(feedback_request("object-in-cup", ["pencil"], step=3))
    second = oracle.answer(feedback_request("object-in-cup", ["pencil"], step=4))
    assert first == "match pencil with pen" and second.startswith(first + "\n") and len(parse(second)) > 1
    assert oracle.answer(feedback_request("object-in-cup", ["pencil"], episode="other")) == first  # a new episode starts afresh
    # a refused answer is rephrased: the next line on its own (here the third request → the last line)
    lines = load_correspondences().objects["pencil"].say
    assert oracle.answer(feedback_request("object-in-cup", ["pencil"], step=5, error="did not parse")) == lines[-1]


def test_oracle_identity_for_id_objects_and_pass_for_nothing_known() -> None:
    oracle = OracleExpert(load_correspondences())
    assert oracle.answer(feedback_request("object-in-cup", ["table", "pen"])) == "match pen with pen"
    assert oracle.answer(feedback_request("sweep-trash", ["table"])) == "pass"
    assert oracle.answer(feedback_request("sweep-trash", ["pencil"])) == "pass"  # an entry of the other task does not apply


def test_user_file_adds_an_object_with_phases(tmp_path: Path) -> None:
    f = tmp_path / "mine.yaml"
    f.write_text("objects:\n  cork:\n    task: object-in-cup\n    corresponds_to: marker\n"
                 "    say: [match cork with marker]\n    phase:\n      - from_step: 40\n"
                 "        say: [align top of cork with marker]\n")
    oracle = OracleExpert(load_correspondences([f]))
    assert oracle.answer(feedback_request("object-in-cup", ["cork"], step=10)) == "match cork with marker"
    assert oracle.answer(feedback_request("object-in-cup", ["cork"], step=45)) == "align top of cork with marker"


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


def _terminal(tmp_path: Path, answers: list[str], said: list[str]) -> TerminalExpert:
    it = iter(answers)
    return TerminalExpert(view_dir=tmp_path, ask=lambda _p: next(it), say=said.append)


def test_terminal_expert_asks_again_with_a_suggestion_after_text_it_cannot_read(tmp_path: Path) -> None:
    said: list[str] = []
    expert = _terminal(tmp_path, ["sweep the doritos down please", "match doritos with m&ms"], said)
    assert expert.answer(feedback_request("sweep-trash", ["doritos"], step=7)) == "match doritos with m&ms"
    assert any(s.strip().startswith("try: match doritos with") for s in said), said  # a suggestion, not the grammar
    assert (tmp_path / "ep-7.png").is_file()


def test_terminal_expert_reads_plain_words_and_offers_the_proposal(tmp_path: Path) -> None:
    from services.expert.proposals import Proposal

    said: list[str] = []
    req = feedback_request("object-in-cup", ["pencil"], step=2)
    # a plain sentence naming no object: the one in view, shown as its template and confirmed
    assert _terminal(tmp_path, ["it's basically a pen", "y"], said).answer(req) == "match pencil with pen"
    assert any("understood as: 'match pencil with pen'" in s for s in said)
    proposal = Proposal("match pencil with pen", "pencil", "pen", 0.9, "")
    said.clear()  # Enter takes the proposal it was shown
    assert _terminal(tmp_path, [""], said).answer(req, proposal) == "match pencil with pen"
    assert any("proposal: match pencil with pen" in s for s in said)


def test_the_terminal_sheet_shows_each_camera_at_192_px_at_least() -> None:
    from services.expert.terminal import MIN_CAMERA_PX, sheet

    req = feedback_request("object-in-cup", ["pencil"])
    img = sheet(type(req)(req.request_id, req.episode_id, 0, req.task, "no-description",
                          images={"front": np.zeros((96, 96, 3), np.uint8), "wrist": np.zeros((96, 96, 3), np.uint8)},
                          candidate_images=[np.zeros((96, 96, 3), np.uint8)] * 3))
    assert img is not None and img.shape[0] >= MIN_CAMERA_PX + MIN_CAMERA_PX // 2 and img.shape[1] >= 2 * MIN_CAMERA_PX
