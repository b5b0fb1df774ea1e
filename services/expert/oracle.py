"""The oracle expert: plays the human from a correspondence file, answering in the templated
language (``aba_proto.language``) as a person would.

For a FeedbackRequest it looks at the semantic labels seen in the current observation
(``request.labels``): the first label with an entry for the request's task decides the answer.
Within an episode the k-th request in the current phase gets the first k+1 lines of the entry's
``say`` list (each new question adds a refinement); after a refused answer (``request.error``)
it rephrases: the next line of the list on its own; a phase (``from_step``) replaces the list
from that control step on. An ID object gets the identity ``match X with X``; with no known
object in view the oracle says ``pass``. A request that already carries some of the entry's
lines as its description in force (``request.description``, e.g. one the gateway's memory gave)
is answered with the next line added, as a person reading it would. File format:
``services/expert/correspondences.toml``.

With ``confirm_proposals`` the oracle plays a person shown the gateway's proposal: it confirms
it (answers the proposal's text) only when the proposal pairs the object with the ID object its
file names (``corresponds_to``; the identity for an ID object), and otherwise answers as usual
(the person edits the text); ``confirmed`` and ``rejected`` count the two.
"""

from __future__ import annotations

import logging
import tomllib
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

from aba_domain.user_files import user_files
from aba_proto import FeedbackRequest
from aba_proto.language import LanguageError, parse

if TYPE_CHECKING:
    from .proposals import Proposal

log = logging.getLogger(__name__)


class ExpertFileError(ValueError):
    """A correspondence file problem; names the file, the entry and the field."""


@dataclass(frozen=True)
class Phase:
    from_step: int
    say: tuple[str, ...]


@dataclass(frozen=True)
class ObjectEntry:
    label: str
    task: str
    corresponds_to: str
    say: tuple[str, ...]
    phases: tuple[Phase, ...] = ()

    def lines_at(self, step: int) -> tuple[int, tuple[str, ...]]:
        """(phase index, lines) in force at control ``step``."""
        idx, lines = 0, self.say
        for i, ph in enumerate(self.phases, start=1):
            if step >= ph.from_step:
                idx, lines = i, ph.say
        return idx, lines


@dataclass
class Correspondences:
    id_labels: dict[str, tuple[str, ...]] = field(default_factory=dict)
    objects: dict[str, ObjectEntry] = field(default_factory=dict)


def _read(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text()
        raw = tomllib.loads(text) if path.suffix == ".toml" else yaml.safe_load(text)
    except (OSError, tomllib.TOMLDecodeError, yaml.YAMLError) as exc:
        raise ExpertFileError(f"{path}: cannot read ({exc})") from None
    if not isinstance(raw, dict) or not set(raw) <= {"tasks", "objects"}:
        raise ExpertFileError(f"{path}: expected top-level tables 'tasks' and/or 'objects'")
    return raw


def _lines(path: Path, where: str, value: Any) -> tuple[str, ...]:
    if not isinstance(value, list) or not value or not all(isinstance(v, str) and v.strip() for v in value):
        raise ExpertFileError(f"{path}: {where}: field 'say' must be a non-empty list of texts")
    for v in value:
        try:
            parse(v)
        except LanguageError as exc:
            first = str(exc).splitlines()[0]
            raise ExpertFileError(f"{path}: {where}: field 'say': {v!r} does not parse ({first})") from None
    return tuple(value)


def _merge(into: Correspondences, raw: dict[str, Any], path: Path) -> None:
    for task, entry in (raw.get("tasks") or {}).items():
        labels = entry.get("id_labels") if isinstance(entry, dict) else None
        if not isinstance(labels, list) or not all(isinstance(x, str) for x in labels):
            raise ExpertFileError(f"{path}: tasks.{task}: field 'id_labels' must be a list of labels")
        into.id_labels[task] = tuple(labels)
    for label, entry in (raw.get("objects") or {}).items():
        where = f"objects.{label}"
        if not isinstance(entry, dict):
            raise ExpertFileError(f"{path}: {where}: must be a table")
        unknown = set(entry) - {"task", "corresponds_to", "say", "phase"}
        if unknown:
            raise ExpertFileError(f"{path}: {where}: unknown field(s) {sorted(unknown)}")
        for key in ("task", "corresponds_to"):
            if not isinstance(entry.get(key), str):
                raise ExpertFileError(f"{path}: {where}: field {key!r} is required (text)")
        phases = []
        for i, ph in enumerate(entry.get("phase") or []):
            if not isinstance(ph, dict) or not isinstance(ph.get("from_step"), int) or ph["from_step"] < 0:
                raise ExpertFileError(f"{path}: {where}.phase[{i}]: field 'from_step' must be an int >= 0")
            phases.append(Phase(ph["from_step"], _lines(path, f"{where}.phase[{i}]", ph.get("say"))))
        into.objects[label] = ObjectEntry(label, entry["task"], entry["corresponds_to"],
                                          _lines(path, where, entry.get("say")),
                                          tuple(sorted(phases, key=lambda p: p.from_step)))


def load_correspondences(extra: Sequence[str | Path] | None = None) -> Correspondences:
    """The built-in file, then each user file on top (entries added or replaced whole); ``extra``
    holds files or folders of them (:func:`aba_domain.user_files.user_files`)."""
    out = Correspondences()
    builtin = resources.files("services.expert").joinpath("correspondences.toml")
    with resources.as_file(builtin) as path:
        _merge(out, _read(Path(path)), Path(path))
    for p in user_files(extra or []):
        _merge(out, _read(Path(p)), Path(p))
    return out


class OracleExpert:
    """Answers FeedbackRequests from :class:`Correspondences`; counts requests per episode."""

    name = "oracle"

    def __init__(self, correspondences: Correspondences, confirm_proposals: bool = False) -> None:
        self.table = correspondences
        self.confirm_proposals = confirm_proposals
        self.asked: Counter[tuple[str, str, int]] = Counter()  # (episode, label, phase) → answers given
        self.confirmed = 0  # proposals accepted (confirm_proposals)
        self.rejected = 0  # proposals answered with the oracle's own text instead
        self._unknown: set[tuple[str, str]] = set()  # (task, object) already logged as unknown

    def expected_id_object(self, task: str, label: str) -> str | None:
        """The ID object the file pairs ``label`` with in ``task`` (itself for an ID object), or None."""
        entry = self.table.objects.get(label)
        if entry is not None and entry.task == task:
            return entry.corresponds_to
        return label if label in self.table.id_labels.get(task, ()) else None

    def accepts(self, task: str, proposal: Proposal) -> bool:
        """Does ``proposal`` pair its object with the ID object the file names?"""
        try:
            pairs = parse(proposal.text).pairs
        except LanguageError:
            return False
        want = self.expected_id_object(task, proposal.ood_object)
        return want is not None and pairs == ((proposal.ood_object, want),)

    def answer(self, req: FeedbackRequest, proposal: Proposal | None = None) -> str:
        if self.confirm_proposals and proposal is not None and not req.error:
            if self.accepts(req.task, proposal):
                self.confirmed += 1
                self._count(req, proposal.ood_object)
                return proposal.text
            self.rejected += 1
        return self._own_answer(req)

    def note(self, req: FeedbackRequest) -> str:
        """What to record beside the answer to ``req``: the objects in view that the files have no
        correspondence for and that are no ID object of the task, which the oracle cannot describe
        (it passes on them). Logged once per object."""
        ids = self.table.id_labels.get(req.task, ())
        unknown = [lb for lb in dict.fromkeys(req.labels) if lb and lb not in ids
                   and (lb not in self.table.objects or self.table.objects[lb].task != req.task)]
        for lb in unknown:
            if (req.task, lb) not in self._unknown:
                self._unknown.add((req.task, lb))
                log.warning("the oracle has no correspondence for %r in %s: it passes on it (add it with "
                            "--expert-file FILE)", lb, req.task)
        if not unknown:
            return ""
        return (f"the oracle has no correspondence for {', '.join(repr(x) for x in unknown)} in {req.task} "
                "(--expert-file FILE adds one)")

    def _count(self, req: FeedbackRequest, label: str) -> None:
        entry = self.table.objects.get(label)
        if entry is not None and entry.task == req.task:
            self.asked[(req.episode_id, label, entry.lines_at(req.step)[0])] += 1

    def _own_answer(self, req: FeedbackRequest) -> str:
        seen = [lbl for lbl in req.labels if lbl]
        for label in seen:
            entry = self.table.objects.get(label)
            if entry is not None and entry.task == req.task:
                phase, lines = entry.lines_at(req.step)
                key = (req.episode_id, label, phase)
                n = self.asked[key]
                self.asked[key] += 1
                if req.error:  # the last answer was refused: rephrase, i.e. say the next line on its own
                    return lines[min(n, len(lines) - 1)]
                n = max(n, _lines_given(lines, req.description))
                return "\n".join(lines[: min(n + 1, len(lines))])
        for label in seen:
            if label in self.table.id_labels.get(req.task, ()):
                return f"match {label} with {label}"
        return "pass"


def _lines_given(lines: tuple[str, ...], description: str) -> int:
    """How many of ``lines``, from the first, the description in force already says."""
    said = [ln.strip() for ln in description.splitlines() if ln.strip()]
    n = 0
    while n < min(len(lines), len(said)) and said[n] == lines[n]:
        n += 1
    return n
