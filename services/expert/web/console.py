"""The web console's state, shared by the gateway's answer threads and the web server.

:class:`Console` is an expert backend (``name``, ``answer(req) -> str``): ``answer`` puts the
question in the queue and blocks until a person answers it in a browser, or until the gateway's
timeout (the gateway then replies with its fallback; the console shows the question as timed out
and refuses a late answer). The first answer that parses wins; a browser that answers a question
already answered is told so. Every change bumps ``version`` and calls the listeners (the web
server pushes a fresh snapshot to every open browser).

Episodes: the questions and answers of each episode (those the gateway answered from its memory
too, :meth:`answered_by_gateway`), and its outcome from ``sim/episode`` (:meth:`on_episode`).
The countdown runs from when the gateway got the question (:meth:`arrived`), and the console
stops taking answers a little before the gateway falls back. A question's images are drawn with the segmentation it carries, its
segments named by its ``label_names`` (else by the catalogue's label table).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from aba_domain.catalog import Catalog, default_catalog
from aba_domain.embedding_bank import BankError, load_bank
from aba_domain.mask_index import MaskIndex, MaskIndexError, index_labels, load_index
from aba_proto import EpisodeSummary, FeedbackRequest

from ..reading import Vocabulary, read_answer, vocabulary
from .views import question_view

log = logging.getLogger(__name__)

KEEP_ANSWERED = 20  # answered / timed-out questions kept on screen
KEEP_EPISODES = 10
DEADLINE_MARGIN_S = 0.25


class AnswerRefused(ValueError):
    """An answer that was not taken: the question is unknown, already answered or timed out, or
    the text does not parse. The message says which."""


@dataclass
class Question:
    req: FeedbackRequest
    vocab: Vocabulary
    view: dict[str, Any]
    asked_at: float  # wall clock (s since the epoch)
    deadline: float  # wall clock
    state: str = "pending"  # pending | answered | timed-out
    answer: str = ""
    answered_by: str = ""
    proposal: dict[str, Any] | None = None
    done: threading.Event = field(default_factory=threading.Event)

    def as_json(self, with_view: bool) -> dict[str, Any]:
        r = self.req
        out = {"id": r.request_id, "episode": r.episode_id, "step": r.step, "task": r.task, "reason": r.reason,
               "entropy": r.entropy, "description": r.description, "error": r.error.split("\n", 1)[0],
               "labels": list(r.labels), "asked_at": self.asked_at, "deadline": self.deadline, "state": self.state,
               "answer": self.answer, "answered_by": self.answered_by, "proposal": self.proposal}
        if with_view:
            out.update(self.view)
        return out


@dataclass
class Episode:
    episode_id: str
    task: str = ""
    condition: str = ""
    questions: list[str] = field(default_factory=list)  # request ids, in order
    outcome: dict[str, Any] | None = None


class Console:
    """Expert backend and shared state of the web console (module docstring)."""

    name = "web"

    def __init__(self, timeout_s: float = 30.0, catalog: Catalog | None = None,
                 checkpoints: Path | None = None) -> None:
        self.timeout_s = float(timeout_s)
        self.checkpoints = None if checkpoints is None else Path(checkpoints)
        self._index_labels: dict[str, list[str] | None] = {}
        self._id_rows: dict[str, tuple[MaskIndex, np.ndarray] | None] = {}  # task → (mask index, episode starts)
        self.catalog = catalog or default_catalog()
        self.table = self.catalog.labels()
        self.memory: Any = None  # a CorrespondenceMemory, when the gateway has one
        self.version = 0
        self._lock = threading.RLock()
        self._questions: OrderedDict[str, Question] = OrderedDict()
        self._episodes: OrderedDict[str, Episode] = OrderedDict()
        self._listeners: list[Callable[[], None]] = []
        self._arrived: OrderedDict[str, float] = OrderedDict()  # request id → when the gateway got it (wall)
        self._gateway_rows: dict[str, dict[str, Any]] = {}  # request id → a question the gateway answered itself

    # ------------------------------------------------------------------ listeners
    def subscribe(self, listener: Callable[[], None]) -> Callable[[], None]:
        """Call ``listener()`` (from any thread) after every change; returns the unsubscribe."""
        with self._lock:
            self._listeners.append(listener)

        def unsubscribe() -> None:
            with self._lock:
                if listener in self._listeners:
                    self._listeners.remove(listener)

        return unsubscribe

    def _changed(self) -> None:
        with self._lock:
            self.version += 1
            listeners = list(self._listeners)
        for fn in listeners:
            try:
                fn()
            except Exception:
                log.exception("console listener failed")

    # ------------------------------------------------------------------ inputs from the gateway
    def on_episode(self, summary: EpisodeSummary) -> None:
        with self._lock:
            ep = self._episode(summary.episode_id)
            ep.task, ep.condition = summary.task, summary.condition
            ep.outcome = {"success": summary.success, "steps": summary.steps, "reason": summary.reason,
                          "subgoals": dict(summary.subgoals), "seed": summary.seed}
        self._changed()

    def _episode(self, episode_id: str) -> Episode:
        ep = self._episodes.get(episode_id)
        if ep is None:
            ep = self._episodes[episode_id] = Episode(episode_id)
            while len(self._episodes) > KEEP_EPISODES:
                self._episodes.popitem(last=False)
        return ep

    # ------------------------------------------------------------------ the backend
    def answer(self, req: FeedbackRequest, proposal: Any = None) -> str:
        """Queue ``req`` and block until a person answers (or the gateway's timeout passes:
        ``TimeoutError``, the gateway has fallen back by then). ``proposal``: the gateway's
        proposed description (a :class:`services.expert.proposals.Proposal`), pre-filled in the
        answer box for the person to confirm or edit."""
        index_labels = self.index_labels(req.task)
        vocab = vocabulary(req, self.catalog, index_labels)
        table = dict(enumerate(req.label_names)) if req.label_names else self.table
        view = question_view(req, req.segmentation, table, vocab, index_labels, self.candidate_masks(req))
        with self._lock:
            asked_at = self._arrived.pop(req.request_id, None) or time.time()
        q = Question(req, vocab, view, asked_at, asked_at + self.timeout_s)
        if proposal is not None:
            q.proposal = {"text": str(proposal.text), "ood_object": str(proposal.ood_object),
                          "id_object": str(proposal.id_object), "confidence": float(proposal.confidence),
                          "why": str(proposal.why)}
        with self._lock:
            self._questions[req.request_id] = q
            ep = self._episode(req.episode_id)
            ep.task = ep.task or req.task
            if req.request_id not in ep.questions:
                ep.questions.append(req.request_id)
        self._changed()
        # a little before the gateway's own deadline, so that an answer taken is one the robot gets
        answered = q.done.wait(max(0.0, q.deadline - time.time() - DEADLINE_MARGIN_S))
        with self._lock:
            if not answered and q.state == "pending":
                q.state = "timed-out"
                q.answer = req.description or "pass"
                q.answered_by = "timeout"
            self._trim()
        self._changed()
        if q.state == "answered":
            return q.answer
        raise TimeoutError(f"no answer to {req.request_id} within {self.timeout_s:.0f} s")

    def arrived(self, request_id: str) -> None:
        """The gateway got ``request_id`` now: its countdown starts here, not when it reaches the console."""
        with self._lock:
            self._arrived[request_id] = time.time()
            while len(self._arrived) > 100:
                self._arrived.popitem(last=False)

    def answered_by_gateway(self, req: FeedbackRequest, text: str, who: str) -> None:
        """A question the gateway answered without the console (from its memory): kept in its episode."""
        with self._lock:
            self._arrived.pop(req.request_id, None)
            self._gateway_rows[req.request_id] = {"id": req.request_id, "step": req.step, "reason": req.reason,
                                                  "state": "answered", "answer": text, "answered_by": who}
            while len(self._gateway_rows) > 200:
                self._gateway_rows.pop(next(iter(self._gateway_rows)))
            ep = self._episode(req.episode_id)
            ep.task = ep.task or req.task
            ep.questions.append(req.request_id)
        self._changed()

    def index_labels(self, task: str) -> list[str] | None:
        """The labels of the task's ID mask index (``<checkpoints>/<task>/masks-sim.npz``, what
        the matcher's ID vocabulary and the drawn ID frames come from), or None without it."""
        if self.checkpoints is None:
            return None
        if task not in self._index_labels:
            try:
                self._index_labels[task] = index_labels(self.checkpoints / task / "masks-sim.npz")
            except MaskIndexError as exc:
                log.warning("ID labels of %s from the catalogue instead: %s", task, exc)
                self._index_labels[task] = None
        return self._index_labels[task]

    def candidate_masks(self, req: FeedbackRequest) -> list[dict[str, np.ndarray]] | None:
        """Each retrieved frame's ID masks (label → (H, W) bool, front camera), looked up by its
        ``candidate_ids`` in the checkpoint's mask index; None without them (the frames are then
        shown without outlines, logged once per task)."""
        if self.checkpoints is None or req.candidate_ids is None or not len(req.candidate_ids):
            return None
        if req.task not in self._id_rows:
            try:
                index = load_index(self.checkpoints / req.task / "masks-sim.npz")
                episode = load_bank(self.checkpoints / req.task).episode
                starts = np.searchsorted(episode, np.arange(int(episode.max()) + 1))
                self._id_rows[req.task] = (index, starts) if len(episode) == len(index) else None
            except (MaskIndexError, BankError) as exc:
                log.warning("the ID frames of %s are shown without outlines: %s", req.task, exc)
                self._id_rows[req.task] = None
        found = self._id_rows[req.task]
        if found is None:
            return None
        index, starts = found
        try:
            return [index.frame_masks(int(starts[t]) + int(s), "front") for t, s in req.candidate_ids]
        except (IndexError, KeyError, ValueError):
            return None

    def _trim(self) -> None:
        done = [k for k, q in self._questions.items() if q.state != "pending"]
        live_eps = set(self._episodes)
        for k in done[:-KEEP_ANSWERED] + [k for k in done if self._questions[k].req.episode_id not in live_eps]:
            self._questions.pop(k, None)

    # ------------------------------------------------------------------ inputs from browsers
    def preview(self, request_id: str, text: str) -> dict[str, Any]:
        """The live preview of ``text`` as an answer to ``request_id``."""
        with self._lock:
            q = self._questions.get(request_id)
        if q is None:
            raise AnswerRefused(f"no question {request_id!r}")
        return read_answer(text, q.vocab)

    def submit(self, request_id: str, text: str, who: str = "") -> str:
        """Answer ``request_id`` with ``text`` (it must parse as a template: a plain sentence is
        confirmed as its template text first). The first answer wins. Returns the text sent."""
        if not isinstance(text, str) or not text.strip():
            raise AnswerRefused("empty answer: type a description (or 'pass')")
        with self._lock:
            q = self._questions.get(request_id)
            if q is None:
                raise AnswerRefused(f"no question {request_id!r}")
            if q.state != "pending":
                by = f" by {q.answered_by}" if q.answered_by and q.state == "answered" else ""
                raise AnswerRefused(f"question {request_id} is already {q.state}{by}: {q.answer!r}")
            p = read_answer(text, q.vocab)
            if not p["ok"]:
                raise AnswerRefused(f"not sent, it does not parse: {p['error']}")
            if p["mapped"]:
                raise AnswerRefused(f"not sent: a plain sentence; confirm its template text {p['text']!r}")
            q.state, q.answer, q.answered_by = "answered", p["text"], who or "a browser"
            q.done.set()
        self._changed()
        return p["text"]

    # ------------------------------------------------------------------ what the browsers see
    def snapshot(self) -> dict[str, Any]:
        """Everything a browser shows; images only for the pending questions."""
        with self._lock:
            questions = [q.as_json(with_view=q.state == "pending") for q in self._questions.values()]
            episodes = []
            for ep in reversed(self._episodes.values()):
                rows = []
                for rid in ep.questions:
                    q = self._questions.get(rid)
                    if q is not None:
                        rows.append({"id": rid, "step": q.req.step, "reason": q.req.reason, "state": q.state,
                                     "answer": q.answer, "answered_by": q.answered_by})
                    elif rid in self._gateway_rows:
                        rows.append(self._gateway_rows[rid])
                episodes.append({"id": ep.episode_id, "task": ep.task, "condition": ep.condition,
                                 "questions": rows, "outcome": ep.outcome})
            return {"version": self.version, "now": time.time(), "timeout_s": self.timeout_s,
                    "questions": questions, "episodes": episodes, "memory": self.memory_entries()}

    # ------------------------------------------------------------------ correspondence memory
    def memory_entries(self) -> list[dict[str, Any]] | None:
        """The remembered correspondences, or None when the gateway keeps none."""
        if self.memory is None:
            return None
        try:
            return [{"task": e.task, "obj": e.obj, "description": e.description,
                     "updated_at": float(e.updated_at), "uses": int(e.uses), "settled": bool(e.settled)}
                    for e in self.memory.entries()]
        except Exception as exc:
            log.warning("cannot list the correspondence memory (%s: %s)", type(exc).__name__, exc)
            return []

    def memory_edit(self, op: str, task: str, obj: str, description: str = "") -> None:
        """``remember`` (the description must parse), ``forget`` or ``unsettle`` (ask again when the
        modes disagree) one remembered correspondence."""
        if self.memory is None:
            raise AnswerRefused("this gateway keeps no correspondence memory (--no-memory)")
        if not all(isinstance(x, str) and x.strip() for x in (task, obj)):
            raise AnswerRefused("task and object are required")
        if op == "forget":
            if not self.memory.forget(task, obj):
                raise AnswerRefused(f"nothing remembered for {obj!r} in {task}")
        elif op == "unsettle":
            entry = self.memory.lookup(task, obj)
            if entry is None or not self.memory.settle(task, obj, entry.description, settled=False):
                raise AnswerRefused(f"nothing remembered for {obj!r} in {task}")
        elif op == "remember":
            fake = FeedbackRequest("memory", "memory", 0, task, "memory", labels=[obj])
            p = read_answer(description if isinstance(description, str) else "", vocabulary(fake, self.catalog))
            if not p["ok"] or p["mapped"]:
                raise AnswerRefused(f"not saved, it does not parse: {p.get('error') or 'confirm the template text'}")
            self.memory.remember(task, obj, p["text"])
        else:
            raise AnswerRefused(f"unknown memory operation {op!r}")
        self._changed()
