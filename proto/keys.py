"""Zenoh key expressions: the key table is the code.

All keys live under ``aba/<namespace>/`` (namespace: one key chunk such as a robot name, default
``sim0``), so several robots or experiments can share one Zenoh network. Layout, in the spirit of
rmw_zenoh's design notes: any tool can rebuild the graph of live processes from the liveliness
tokens alone, and every service instance answers a status query on its own key.

:data:`KEY_TABLE` declares each key once: its pattern, kind, the service that declares it, its
message classes (a queryable's request and reply, a stream's messages) and, for a published
stream, its delivery policy (``block``: a consumer waits for every sample; ``drop``: monitors
want only the newest). :class:`Keys` resolves the entries for a namespace (``keys.sim_obs``,
``keys.status(service, instance)``), the services declare their keys from the entries
(``Service.queryable(SIM_RESET, handler)``), and ``proto/KEYS.md`` is generated from the table
(``python -m aba_proto.keys > proto/KEYS.md``; a test checks they agree).
"""

from __future__ import annotations

import re
import sys
from collections.abc import Callable
from dataclasses import dataclass
from types import SimpleNamespace

from .codec import Message
from .messages import (
    ActFromEmbeddingsRequest,
    ActionChunk,
    ActReply,
    ActRequest,
    Embedding,
    EncodeReply,
    EncodeRequest,
    EpisodeSummary,
    FeedbackReply,
    FeedbackRequest,
    MatchReply,
    MatchRequest,
    Observation,
    OODVerdict,
    ResetRequest,
    ServiceStatus,
)

PREFIX = "aba"
DEFAULT_NAMESPACE = "sim0"
SERVICES = ("sim", "policy", "detector", "matcher", "expert")
KINDS = ("liveliness", "queryable", "publisher", "subscriber")
DELIVERY = ("block", "drop")
_CHUNK = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_\-]{0,62}$")
_PARAM = re.compile(r"<([a-z]+)>")


def check_chunk(value: str, what: str) -> str:
    """A namespace / service / instance id must be one plain key chunk (no ``/ * $ @ #``)."""
    if not isinstance(value, str) or not _CHUNK.match(value):
        raise ValueError(f"invalid {what} {value!r}: use 1-63 characters of [A-Za-z0-9_-], starting with a letter or digit")
    return value


@dataclass(frozen=True)
class KeySpec:
    """One key. ``pattern`` names its parameters in angle brackets (``<ns>`` is the namespace;
    ``<service>``, ``<id>`` are filled in by :meth:`Keys.expr`). ``request``/``reply``: a
    queryable's message classes (``request`` None: no payload); ``messages``: what a stream
    carries; ``delivery``: a publisher's congestion policy."""

    name: str
    pattern: str
    kind: str
    declared_by: str
    meaning: str
    request: type[Message] | None = None
    reply: type[Message] | None = None
    messages: tuple[type[Message], ...] = ()
    delivery: str = ""

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"{self.name}: kind {self.kind!r} is not one of {KINDS}")
        if self.kind == "queryable" and self.reply is None:
            raise ValueError(f"{self.name}: a queryable needs its reply class")
        if self.kind in ("publisher", "subscriber") and not self.messages:
            raise ValueError(f"{self.name}: a stream needs its message class(es)")
        if (self.kind == "publisher") != bool(self.delivery) or (self.delivery and self.delivery not in DELIVERY):
            raise ValueError(f"{self.name}: a publisher (only) has a delivery policy in {DELIVERY}")

    @property
    def params(self) -> tuple[str, ...]:
        """The parameters besides the namespace, in order (``service``, ``id``)."""
        return tuple(p for p in _PARAM.findall(self.pattern) if p != "ns")

    @property
    def message_text(self) -> str:
        """The messages column of KEYS.md."""
        if self.kind == "queryable":
            return f"{self.request.TYPE if self.request else '(empty)'} → {self.reply.TYPE}"  # type: ignore[union-attr]
        return ", ".join(m.TYPE for m in self.messages) or "—"


KEY_TABLE: tuple[KeySpec, ...] = (
    KeySpec("alive", "aba/<ns>/alive/<service>/<id>", "liveliness", "every service instance",
            "token held while the instance runs; `<service>` ∈ sim, policy, detector, matcher, expert"),
    KeySpec("status", "aba/<ns>/<service>/<id>/status", "queryable", "every service instance",
            "health, uptime, counters, rejected-message counts by reason; bad payloads get ErrorReply",
            reply=ServiceStatus),
    KeySpec("sim_reset", "aba/<ns>/sim/reset", "queryable", "sim",
            "start an episode (task, condition, seed); replies with the first observation",
            request=ResetRequest, reply=Observation),
    KeySpec("sim_action", "aba/<ns>/sim/action", "subscriber", "sim",
            "executes the chunk's first `n_execute` targets, one per control step; a chunk whose `start_step` "
            "is not the current step, or for another episode, is refused", messages=(ActionChunk,)),
    KeySpec("sim_obs", "aba/<ns>/sim/obs", "publisher", "sim",
            "one per control step, after reset and after each executed target; the controller waits for each",
            messages=(Observation,), delivery="block"),
    KeySpec("sim_episode", "aba/<ns>/sim/episode", "publisher", "sim",
            "at the end of an episode: sub-goals and success", messages=(EpisodeSummary,), delivery="block"),
    KeySpec("policy_encode", "aba/<ns>/policy/encode", "queryable", "policy",
            "z = E(o) for a batch of observations (the embedding the detector and matcher use)",
            request=EncodeRequest, reply=EncodeReply),
    KeySpec("policy_act", "aba/<ns>/policy/act", "queryable", "policy",
            "an action plan from one observation history (the vanilla policy); the reply carries z",
            request=ActRequest, reply=ActReply),
    KeySpec("policy_act_from_embeddings", "aba/<ns>/policy/act_from_embeddings", "queryable", "policy",
            "plans from B embedding histories in one batched pass (intervention; behaviour modes)",
            request=ActFromEmbeddingsRequest, reply=ActReply),
    KeySpec("detector_score", "aba/<ns>/detector/score", "queryable", "detector",
            "nearest-neighbour cosine score of z against the task's ID bank, calibrated threshold λ",
            request=Embedding, reply=OODVerdict),
    KeySpec("detector_verdict", "aba/<ns>/detector/verdict", "publisher", "detector", "every verdict, for monitors",
            messages=(OODVerdict,), delivery="drop"),
    KeySpec("matcher_match", "aba/<ns>/matcher/<id>/match", "queryable", "each matcher worker",
            "retrieval for one OOD step (aba / policy-embed / dino-embed); one key per worker because a Zenoh `get` "
            "is not load-balanced: callers pick among the live `alive/matcher/<id>` tokens and retry elsewhere "
            "when a worker dies", request=MatchRequest, reply=MatchReply),
    KeySpec("expert_feedback", "aba/<ns>/expert/feedback", "queryable", "expert",
            "the robot asks for (refined) correspondence text; after `--timeout` s the reply falls back to the "
            "description in force (or `pass`) with `timed_out`", request=FeedbackRequest, reply=FeedbackReply),
    KeySpec("expert_log", "aba/<ns>/expert/log", "publisher", "expert",
            "every question and answer, for monitors and records (a few per episode: none may be dropped)",
            messages=(FeedbackRequest, FeedbackReply), delivery="block"),
)
SPECS: dict[str, KeySpec] = {k.name: k for k in KEY_TABLE}
#: the entries by attribute: ``SPEC.sim_obs``
SPEC = SimpleNamespace(**SPECS)


@dataclass(frozen=True)
class Keys:
    """The key expressions of :data:`KEY_TABLE` under ``aba/<namespace>``: an attribute per entry
    (``keys.sim_obs``; with parameters a function, ``keys.status(service, instance)``)."""

    namespace: str = DEFAULT_NAMESPACE

    def __post_init__(self) -> None:
        check_chunk(self.namespace, "namespace")

    @property
    def root(self) -> str:
        return f"{PREFIX}/{self.namespace}"

    def expr(self, spec: KeySpec, *args: str, **params: str) -> str:
        """``spec``'s key in this namespace; parameters by position (pattern order) or by name."""
        values = dict(zip(spec.params, args, strict=False)) | params
        missing = [p for p in spec.params if p not in values]
        if missing or len(args) > len(spec.params):
            raise TypeError(f"key {spec.name} takes parameters {spec.params}, got {args} {params}")
        key = spec.pattern.replace("<ns>", self.namespace)
        for p in spec.params:
            key = key.replace(f"<{p}>", check_chunk(values[p], "instance id" if p == "id" else p))
        return key

    # -- wildcards and parsing for the liveliness tokens and status keys
    @property
    def alive_all(self) -> str:
        return f"{self.root}/alive/**"

    def alive_of(self, service: str) -> str:
        return f"{self.root}/alive/{check_chunk(service, 'service')}/*"

    @property
    def status_all(self) -> str:
        return f"{self.root}/*/*/status"

    def parse_alive(self, key: str) -> tuple[str, str] | None:
        """``aba/<ns>/alive/<service>/<id>`` → (service, id); None for any other key."""
        parts = str(key).split("/")
        if len(parts) == 5 and parts[0] == PREFIX and parts[1] == self.namespace and parts[2] == "alive":
            return parts[3], parts[4]
        return None


def _accessor(spec: KeySpec) -> property | Callable[..., str]:
    if spec.params:
        def resolve(self: Keys, *args: str, **params: str) -> str:
            return self.expr(spec, *args, **params)

        resolve.__doc__ = f"``{spec.pattern}`` ({', '.join(spec.params)})"
        return resolve
    return property(lambda self: self.expr(spec), doc=f"``{spec.pattern}``")


for _spec in KEY_TABLE:
    setattr(Keys, _spec.name, _accessor(_spec))


def keys_markdown() -> str:
    """The KEYS.md document, generated from :data:`KEY_TABLE`."""
    lines = [
        "# Zenoh keys",
        "",
        "Generated by `python -m aba_proto.keys > proto/KEYS.md` from `proto/keys.py`; do not edit by hand.",
        "",
        f"`<ns>` is the namespace (default `{DEFAULT_NAMESPACE}`, flag `--namespace`). Payloads are msgpack",
        "envelopes `{type, v, body}` (see `proto/codec.py`); message classes are in `proto/messages.py`.",
        "Every sample, query and reply declares its Zenoh encoding, `application/msgpack;aba.<type>;v=<version>`",
        "(e.g. `application/msgpack;aba.Observation;v=1`), so a subscriber that does not use `aba_proto` can",
        "tell what it gets.",
        "Delivery: `block` — a full transmission queue delays the sample (a consumer waits for each);",
        "`drop` — it is dropped (monitors want only the newest).",
        "",
        "| key expression | kind | declared by | messages | delivery | meaning |",
        "|---|---|---|---|---|---|",
    ]
    for k in KEY_TABLE:
        lines.append(f"| `{k.pattern}` | {k.kind} | {k.declared_by} | {k.message_text} | {k.delivery or '—'} "
                     f"| {k.meaning} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.stdout.write(keys_markdown())
