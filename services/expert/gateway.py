"""The expert gateway's core, without transport: answers FeedbackRequests with correspondence text.

:class:`Gateway` answers one question (:meth:`Gateway.answer`); the service adapter
(:mod:`.service`) serves it on ``expert/feedback``. The backend is the ``oracle`` (a
simulated human from a correspondence file) or the ``terminal`` (a person at a prompt: run it in
your own terminal with ``aba expert --connect ...``). Every request and reply is published on
``expert/log`` for monitors, and requests are counted per episode.

Timeout and fallback: when the backend has not answered within ``--timeout`` seconds the reply
is sent anyway with ``timed_out=True`` and, as text, the description already in force
(``request.description``) or ``pass`` when there is none — so the robot keeps its current
correspondence (or, with ``pass``, ranks its candidates by proprioception alone) and goes on.
A backend that fails instead of answering (a terminal whose input closed) gets the same fallback.

Bounded: the questions still waiting for the backend — those whose asker got the fallback
included, as a person may still be typing — are at most ``max_waiting``; one more is answered
``busy``.

Correspondence memory (``memory``, :mod:`.memory`): each answer that parses is remembered per
task and for each object in view that it describes; a later ``no-description`` question whose
objects in view are all remembered is answered from memory at once (``FeedbackReply.expert == "memory"``) without
asking anyone. The robot asks again when the retrieved set's mode entropy stays above its
threshold (``high-entropy``), and that question goes to the backend — unless it was asked before
and settled: when the backend, asked at high entropy, answers with the description already in
force (or ``pass``: it has nothing to add), the memory marks that description settled for the
objects it describes, and a later high-entropy question with exactly that description in force
is answered from memory with it (the person's own answer to the same question; counted in
``memory_settled``). Any other description written unsettles the entry, and the console can
forget it. A remembered description the matcher then refuses (the next question carries
``error``) is forgotten. A memory that fails is
logged and the question goes to the backend.

Proposals (``proposer``, :mod:`.proposals`): a ``no-description`` question that memory does not
answer gets a proposed description, given to a backend whose ``answer`` takes a ``proposal``
(``answer(req, proposal)``) and returned in ``FeedbackReply.proposal``.
"""

from __future__ import annotations

import contextlib
import inspect
import logging
import os
import threading
import time
from collections import Counter
from collections.abc import Callable
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from pathlib import Path

from aba_proto import FeedbackReply, FeedbackRequest, Message
from aba_proto.language import LanguageError, parse, resolve_label
from aba_runtime.service import RequestError

from .memory import CorrespondenceMemory, MemoryFileError
from .oracle import OracleExpert, load_correspondences
from .proposals import Proposal, Proposer
from .terminal import TerminalExpert

#: seconds a stopping gateway waits for the proposals' warm-up (it takes a few seconds)
WARM_UP_JOIN_S = 30.0
log = logging.getLogger(__name__)


class Gateway:
    """Memory, proposals, the backend and its timeout, for one question at a time or several.

    ``concurrent``: the backend may hold several questions at once (the web console shows every
    waiting one); by default it gets one at a time, as a person at a terminal answers.
    ``on_log(message)`` sees every question and reply (the adapter publishes them), ``on_error(why)``
    every backend failure."""

    def __init__(self, backend: OracleExpert | TerminalExpert | None = None, timeout_s: float = 30.0,
                 slow_ms: float = 0.0, memory: CorrespondenceMemory | None = None, proposer: Proposer | None = None,
                 concurrent: bool = False, max_waiting: int = 8) -> None:
        self.backend = backend or OracleExpert(load_correspondences())
        self.timeout_s, self.max_waiting = timeout_s, max_waiting
        self.slow_ms = float(slow_ms)  # fault injection: each answer takes this much longer (ms)
        self.memory = memory  # None: nothing remembered
        self.proposer = proposer  # None: no proposals
        self.stats: Counter[str] = Counter()
        self.per_episode: Counter[str] = Counter()
        self.on_log: Callable[[Message], None] = lambda _msg: None
        self.on_error: Callable[[str], None] = lambda why: log.warning("%s", why)
        # episode → (task, ((object, description), ...)): its last description from or into memory
        self._remembered: dict[str, tuple[str, tuple[tuple[str, str], ...]]] = {}
        self._remembered_lock = threading.Lock()
        # one question at a time (a person at a prompt answers one at a time), unless ``concurrent``
        self._one_at_a_time: contextlib.AbstractContextManager = (contextlib.nullcontext() if concurrent
                                                                  else threading.Lock())
        self._backlog = threading.BoundedSemaphore(max_waiting)  # questions the backend has not answered yet
        self._warm_up: threading.Thread | None = None  # the proposals' warm-up, while it runs

    def set_max_waiting(self, n: int) -> None:
        """At most ``n`` questions wait for the backend at once (before the first question)."""
        self.max_waiting, self._backlog = n, threading.BoundedSemaphore(n)

    def start(self) -> None:
        """Build the proposals' ID side in the background, before the first question."""
        if self.proposer is not None:
            self._warm_up = threading.Thread(target=self.proposer.warm_up, name="expert-proposals", daemon=True)
            self._warm_up.start()

    def close(self) -> None:
        """Let the proposals' warm-up end first (bounded): a process that exits while that thread
        is inside OpenCV aborts ("terminate called without an active exception", exit -6)."""
        warm = self._warm_up
        if warm is not None and warm.is_alive():
            warm.join(WARM_UP_JOIN_S)
            if warm.is_alive():
                log.warning("the proposals' warm-up still runs after %.0f s; exiting anyway", WARM_UP_JOIN_S)

    def _submit(self, req: FeedbackRequest, proposal: Proposal | None = None) -> Future[str]:
        """Ask the backend in a daemon thread (a person who never answers must not keep the process alive)."""
        future: Future[str] = Future()
        backlog = self._backlog
        assert backlog is not None
        if not backlog.acquire(blocking=False):
            self.stats["busy"] += 1
            raise RequestError(f"busy: {self.max_waiting} questions still wait for the expert", code="busy")

        def work() -> None:
            try:
                with self._one_at_a_time:
                    try:
                        if self.slow_ms > 0:
                            time.sleep(self.slow_ms / 1e3)
                        if proposal is not None and _takes_proposal(self.backend):
                            future.set_result(self.backend.answer(req, proposal))  # type: ignore[call-arg]
                        else:
                            future.set_result(self.backend.answer(req))
                    except BaseException as exc:  # EOFError from a closed terminal included
                        future.set_exception(exc)
            finally:
                backlog.release()

        threading.Thread(target=work, name="expert-answer", daemon=True).start()
        return future

    def answer(self, req: FeedbackRequest) -> FeedbackReply:
        """The reply to one question: from memory, or the backend's answer within ``timeout_s``, or
        the fallback; ``RequestError`` (``busy``) when ``max_waiting`` questions already wait."""
        t0 = time.monotonic()
        hooks = self.backend
        if hasattr(hooks, "arrived"):  # the console counts down from the question's arrival
            hooks.arrived(req.request_id)
        if req.error:
            self._forget_refused(req)
        text = self.recall(req)
        if text is not None:
            self.stats["memory_answers"] += 1
            self.on_log(req)
            reply = FeedbackReply(req.request_id, text=text, expert="memory", latency_s=time.monotonic() - t0)
            self.on_log(reply)
            if hasattr(hooks, "answered_by_gateway"):
                hooks.answered_by_gateway(req, text, "memory")
            return reply
        proposal = self._propose(req)
        future = self._submit(req, proposal)  # RequestError "busy" when too many questions wait
        self.per_episode[req.episode_id] += 1
        self.stats["requests"] += 1
        self.on_log(req)
        try:
            text, timed_out = future.result(timeout=self.timeout_s), False
        except FutureTimeout:
            text, timed_out = (req.description or "pass"), True
            self.stats["timeouts"] += 1
            log.warning("expert did not answer %s within %.0f s; falling back to %r", req.request_id,
                             self.timeout_s, text)
        except Exception as exc:  # the backend failed (e.g. the terminal's input closed): same fallback
            text, timed_out = (req.description or "pass"), True
            self.stats["backend_errors"] += 1
            self.on_error(f"expert backend failed: {type(exc).__name__}: {exc}")
        if not timed_out:
            self._remember(req, text)
            self._settle(req, text)
        note = hooks.note(req) if hasattr(hooks, "note") else ""  # e.g. the oracle has no entry for an object
        reply = FeedbackReply(req.request_id, text=text, expert=self.backend.name, timed_out=timed_out,
                              latency_s=time.monotonic() - t0, proposal=proposal.text if proposal else "", note=note)
        self.on_log(reply)
        return reply

    def _described(self, req: FeedbackRequest, text: str) -> tuple[str, ...]:
        """The objects in view that ``text`` describes (its OOD labels resolved against ``req.labels``)."""
        try:
            corr = parse(text)
        except LanguageError:
            return ()
        out = []
        for label in corr.ood_labels:
            try:
                out.append(resolve_label(label, req.labels))
            except LanguageError:
                continue
        return tuple(dict.fromkeys(out))

    def recall(self, req: FeedbackRequest) -> str | None:
        """The description the memory answers a ``no-description`` question with, or None. Only when
        every object in view is remembered (an object nobody described yet is asked about); the
        objects' descriptions are joined, each line once. A ``high-entropy`` question goes to
        :meth:`_recall_settled`."""
        if self.memory is None or req.error or not req.labels:
            return None
        if req.reason == "high-entropy":
            return self._recall_settled(req)
        if req.reason != "no-description":
            return None
        try:
            texts = [(obj, self.memory.recall(req.task, obj)) for obj in dict.fromkeys(req.labels)]
            if any(text is None for _, text in texts):
                return None
            for obj, _ in texts:
                self.memory.mark_used(req.task, obj)
        except MemoryFileError as exc:
            self.stats["memory_errors"] += 1
            log.warning("correspondence memory failed, asking instead: %s", exc)
            return None
        known = tuple((obj, str(text)) for obj, text in texts)
        self._note(req.episode_id, (req.task, known))
        return "\n".join(dict.fromkeys(line for _, text in known for line in text.splitlines()))

    def _recall_settled(self, req: FeedbackRequest) -> str | None:
        """``req.description`` when the person already had nothing to add to it: every object it
        describes has it remembered and settled (None otherwise: the person is asked)."""
        assert self.memory is not None
        objs = self._described(req, req.description)
        if not objs:
            return None
        try:
            settled = [e for obj in objs if (e := self.memory.lookup(req.task, obj)) is not None and e.settled]
            if len(settled) != len(objs):
                return None
            if set().union(*(_lines(e.description) for e in settled)) != _lines(req.description):
                return None  # the description in force is not what was settled
            for obj in objs:
                self.memory.mark_used(req.task, obj)
        except MemoryFileError as exc:
            self.stats["memory_errors"] += 1
            log.warning("correspondence memory failed, asking instead: %s", exc)
            return None
        self.stats["memory_settled"] += 1
        self._note(req.episode_id, (req.task, tuple((e.obj, e.description) for e in settled)))
        return req.description

    def _settle(self, req: FeedbackRequest, text: str) -> None:
        """A high-entropy question the backend had nothing to add to: settle the description in force."""
        if (self.memory is None or req.reason != "high-entropy" or not req.description
                or (text != "pass" and _lines(text) != _lines(req.description))):
            return
        try:
            for obj in self._described(req, req.description):
                entry = self.memory.lookup(req.task, obj)
                if entry is not None and _lines(entry.description) <= _lines(req.description):
                    self.memory.settle(req.task, obj, entry.description)
        except MemoryFileError as exc:
            self.stats["memory_errors"] += 1
            log.warning("correspondence memory failed, not settled: %s", exc)

    def _remember(self, req: FeedbackRequest, text: str) -> None:
        """Keep an answer that parses for each object in view it describes (``pass`` is not kept)."""
        if self.memory is None or req.reason == "shadow":
            return
        objs = self._described(req, text)
        try:
            for obj in objs:
                self.memory.remember(req.task, obj, text)
        except MemoryFileError as exc:
            self.stats["memory_errors"] += 1
            log.warning("correspondence memory failed, not remembered: %s", exc)
            return
        except ValueError:  # does not parse, or pass: nothing to keep
            return
        if objs:
            self._note(req.episode_id, (req.task, tuple((obj, text) for obj in objs)))

    def _note(self, episode_id: str, what: tuple[str, tuple[tuple[str, str], ...]]) -> None:
        """The episode's last description from or into memory (forgotten if the matcher refuses it)."""
        with self._remembered_lock:
            self._remembered[episode_id] = what
            while len(self._remembered) > 1000:  # episodes long over
                self._remembered.pop(next(iter(self._remembered)))

    def _forget_refused(self, req: FeedbackRequest) -> None:
        """The matcher refused this episode's last answer: forget it where it is still remembered."""
        with self._remembered_lock:
            last = self._remembered.pop(req.episode_id, None)
        if self.memory is None or last is None:
            return
        task, known = last
        try:
            for obj, text in known:
                if self.memory.recall(task, obj) == text:
                    self.memory.forget(task, obj)
                    self.stats["memory_forgotten"] += 1
        except MemoryFileError as exc:
            log.warning("correspondence memory failed: %s", exc)

    def _propose(self, req: FeedbackRequest) -> Proposal | None:
        """A proposal for a ``no-description`` question (None without a proposer, or on weak evidence)."""
        if self.proposer is None or req.reason != "no-description" or req.error:
            return None
        try:
            proposal = self.proposer.propose(req)
        except Exception as exc:  # a proposal is a help: never a reason to fail the question
            log.warning("no proposal for %s (%s: %s)", req.request_id, type(exc).__name__, exc)
            return None
        self.stats["proposals"] += int(proposal is not None)
        return proposal


def _lines(text: str) -> set[str]:
    """The clause lines of a description, stripped (the order of lines does not change its meaning)."""
    return {ln.strip() for ln in str(text).splitlines() if ln.strip()}


def _takes_proposal(backend: object) -> bool:
    """Does the backend's ``answer`` accept a ``proposal`` (``answer(req, proposal)``)?"""
    try:
        return "proposal" in inspect.signature(backend.answer).parameters  # type: ignore[attr-defined]
    except (TypeError, ValueError, AttributeError):
        return False


def default_memory_path() -> Path:
    """Where a person's memory lives by default: ``$XDG_STATE_HOME/aba/expert-memory.sqlite``
    (``~/.local/state/aba/...`` when unset), as a shell keeps its history."""
    state = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(state) / "aba" / "expert-memory.sqlite"
