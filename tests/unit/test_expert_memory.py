"""The correspondence memory: persisted across instances, validated with the project's parser,
atomic, and a corrupt or foreign file refused with its name and left untouched."""

from __future__ import annotations

import sqlite3
import stat
import threading
from pathlib import Path

import numpy as np
import pytest

from services.expert.memory import CorrespondenceMemory, MemoryEntry, MemoryFileError


def test_remember_recall_forget_persist_across_instances(tmp_path: Path) -> None:
    f = tmp_path / "sub" / "memory.sqlite"
    with CorrespondenceMemory(f) as mem:
        assert mem.recall("object-in-cup", "pencil") is None and mem.entries() == []
        mem.remember("object-in-cup", "pencil", "match pencil with pen")
        mem.remember("object-in-cup", "Jenga  Block", "match jenga block with marker")
        mem.remember("object-in-cup", "pencil", "match pencil with pen\nalign left and right edges of pencil with pen")
        mem.mark_used("object-in-cup", "pencil")
    with CorrespondenceMemory(f) as mem:  # a new process would see the same
        assert mem.recall("object-in-cup", "pencil").endswith("edges of pencil with pen")
        assert mem.recall("object-in-cup", "jenga block") == "match jenga block with marker"
        assert mem.recall("sweep-trash", "pencil") is None  # per task
        entries = mem.entries()
        assert [(e.task, e.obj, e.uses) for e in entries] == [("object-in-cup", "jenga block", 0),
                                                              ("object-in-cup", "pencil", 1)]
        assert isinstance(entries[0], MemoryEntry) and entries[0].updated_at > 1.7e9
        assert mem.forget("object-in-cup", "pencil") and not mem.forget("object-in-cup", "pencil")
    with CorrespondenceMemory(f) as mem:
        assert [e.obj for e in mem.entries()] == ["jenga block"]


def test_the_memory_file_is_readable_by_its_owner_only(tmp_path: Path) -> None:
    new, old = tmp_path / "new.sqlite", tmp_path / "old.sqlite"
    with CorrespondenceMemory(new) as mem:
        mem.remember("object-in-cup", "pencil", "match pencil with pen")
    sqlite3.connect(old).close()
    old.chmod(0o644)  # made by an earlier version, world-readable
    CorrespondenceMemory(old).close()
    assert [stat.S_IMODE(f.stat().st_mode) for f in (new, old)] == [0o600, 0o600]


def test_settled_holds_for_its_text_only_and_a_new_description_unsettles(tmp_path: Path) -> None:
    f = tmp_path / "memory.sqlite"
    two = "match pencil with pen\nalign left and right edges of pencil with pen"
    with CorrespondenceMemory(f) as mem:
        mem.remember("object-in-cup", "pencil", two)
        assert not mem.lookup("object-in-cup", "pencil").settled
        assert not mem.settle("object-in-cup", "pencil", "match pencil with pen")  # an older text settles nothing
        assert mem.settle("object-in-cup", "Pencil", two)
        mem.remember("object-in-cup", "pencil", two)  # the same text again: still settled
    with CorrespondenceMemory(f) as mem:
        assert mem.lookup("object-in-cup", "pencil").settled and mem.entries()[0].settled
        mem.remember("object-in-cup", "pencil", "match pencil with marker")
        assert not mem.lookup("object-in-cup", "pencil").settled
        assert mem.lookup("object-in-cup", "battery") is None


def test_a_schema_v1_file_is_upgraded_in_place_keeping_its_rows(tmp_path: Path) -> None:
    f = tmp_path / "v1.sqlite"
    db = sqlite3.connect(f)
    db.execute("CREATE TABLE correspondences (task TEXT NOT NULL, obj TEXT NOT NULL, description TEXT NOT NULL, "
               "updated_at REAL NOT NULL, uses INTEGER NOT NULL DEFAULT 0, PRIMARY KEY (task, obj))")
    db.execute("INSERT INTO correspondences VALUES ('sweep-trash', 'doritos', 'match doritos with m&ms', 1.8e9, 3)")
    db.execute("PRAGMA user_version = 1")
    db.commit()
    db.close()
    with CorrespondenceMemory(f) as mem:
        assert mem.entries() == [MemoryEntry("sweep-trash", "doritos", "match doritos with m&ms", 1.8e9, 3, False)]
        assert mem.settle("sweep-trash", "doritos", "match doritos with m&ms")
    db = sqlite3.connect(f)
    assert db.execute("PRAGMA user_version").fetchone()[0] == 2
    db.close()


@pytest.mark.parametrize(("text", "fragment"), [("teleport the pencil", "unknown clause"), ("", "empty description"),
                                                 ("pass", "nothing to remember")])
def test_unparseable_description_is_refused_with_the_parsers_message(text: str, fragment: str) -> None:
    mem = CorrespondenceMemory(None)
    mem.remember("object-in-cup", "pencil", "match pencil with pen")
    with pytest.raises(ValueError, match=fragment):
        mem.remember("object-in-cup", "pencil", text)
    assert mem.recall("object-in-cup", "pencil") == "match pencil with pen"  # nothing lost


def test_corrupt_file_is_named_and_left_as_it_is(tmp_path: Path) -> None:
    f = tmp_path / "memory.sqlite"
    garbage = b"this is not a database at all" * 200
    f.write_bytes(garbage)
    with pytest.raises(MemoryFileError, match=str(f)):
        CorrespondenceMemory(f)
    assert f.read_bytes() == garbage


def test_another_programs_database_is_refused_untouched(tmp_path: Path) -> None:
    f = tmp_path / "other.sqlite"
    db = sqlite3.connect(f)
    db.execute("CREATE TABLE notes (x TEXT)")
    db.commit()
    db.close()
    before = f.read_bytes()
    with pytest.raises(MemoryFileError, match="not a correspondence memory"):
        CorrespondenceMemory(f)
    assert f.read_bytes() == before
    with pytest.raises(MemoryFileError, match="folder"):
        CorrespondenceMemory(tmp_path)


def test_a_write_is_atomic_and_threads_share_an_instance(tmp_path: Path) -> None:
    f = tmp_path / "memory.sqlite"
    mem = CorrespondenceMemory(f)
    errors: list[BaseException] = []

    def write(i: int) -> None:
        try:
            for k in range(20):
                mem.remember("sweep-trash", f"object {i}", f"match object {i} with m&ms" + "\nalign left edge" * (k % 2))
                mem.recall("sweep-trash", f"object {i}")
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=write, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    other = CorrespondenceMemory(f)  # a second connection sees every committed row
    assert len(other.entries()) == 4
    assert all(e.description.endswith("align left edge") for e in other.entries())


# ----------------------------------------------------------------------------- the robot's half
class _Pool:
    """Stands for the matcher pool: the mode entropy each match reports, in turn."""

    retries = 0

    def __init__(self, entropies: list[float]) -> None:
        self.entropies = entropies
        self.texts: list[str] = []

    def match(self, req: object) -> object:
        from aba_proto import MatchReply

        self.texts.append(req.description)  # type: ignore[attr-defined]
        z = np.zeros(5, np.int32)
        return MatchReply("r", "m0", traj_ids=z, steps=z, scores=np.zeros(5, np.float32), mode_labels=z,
                          proprio_dist=np.zeros(5, np.float32), top_m=5, entropy=self.entropies.pop(0))


class _Gateway:
    """Stands for the expert client: a first question answered from memory, the rest by the oracle."""

    def __init__(self) -> None:
        self.asked: list[str] = []

    def ask(self, req: object) -> object:
        from aba_proto import FeedbackReply

        self.asked.append(req.reason)  # type: ignore[attr-defined]
        who = "memory" if req.reason == "no-description" else "oracle"  # type: ignore[attr-defined]
        return FeedbackReply(req.request_id, "match pencil with pen", expert=who)  # type: ignore[attr-defined]


@pytest.mark.parametrize(("entropies", "asked", "to_person"), [
    ([0.0, 0.1], ["no-description"], 0),  # remembered, and the retrieval agrees: nobody asked
    ([0.0, 0.69, 0.69], ["no-description", "high-entropy"], 1),  # the modes still disagree: the person is asked
])
def test_memory_answers_do_not_count_as_questions_to_the_person(entropies: list[float], asked: list[str],
                                                                to_person: int) -> None:
    from aba.loop.episode import AbaConfig, EpisodeRecord
    from aba.loop.intervention import Intervention
    from aba_domain import methods
    from aba_proto import Observation

    rec = EpisodeRecord(task="object-in-cup", condition="pencil", method="aba", seed=0, subgoals={},
                        subgoal_names={}, success=False, steps=0)
    gateway = _Gateway()
    inter = Intervention("object-in-cup", methods.get("aba"), "e", AbaConfig(), _Pool(entropies),  # type: ignore[arg-type]
                         gateway, rec)  # type: ignore[arg-type]
    img = np.zeros((8, 8, 3), np.uint8)
    obs = Observation("e", 0, 0.0, proprio=np.zeros(10, np.float32), images={"front": img})
    _, was_asked = inter.retrieve(obs, np.zeros(4, np.float32))
    assert gateway.asked == asked and was_asked
    assert rec.memory_answers == 1 and rec.feedback_requests == to_person
    assert [d["expert"] for d in rec.descriptions] == ["memory", "oracle"][: len(asked)]


def test_memory_answers_only_when_every_object_in_view_is_remembered() -> None:
    """Two objects in view, one remembered: the other was never described, so the person is asked;
    both remembered: their descriptions joined, each line once."""
    from services.expert.gateway import Gateway

    from ..support import feedback_request

    gateway = Gateway(memory=CorrespondenceMemory(None))
    req = feedback_request("object-in-cup", ["pencil", "battery"])
    req = type(req)(req.request_id, "e", 0, req.task, "no-description", images=req.images, labels=req.labels)
    gateway.memory.remember("object-in-cup", "pencil", "match pencil with pen")  # type: ignore[union-attr]
    assert gateway.recall(req) is None
    gateway.memory.remember("object-in-cup", "battery", "match battery with marker\nmatch pencil with pen")  # type: ignore[union-attr]
    assert gateway.recall(req) == "match pencil with pen\nmatch battery with marker"
    high = type(req)("r2", "e", 0, req.task, "high-entropy", images=req.images, labels=req.labels)
    assert gateway.recall(high) is None  # the modes disagree: that question goes to the person
