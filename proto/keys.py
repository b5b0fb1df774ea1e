"""Zenoh key expressions: the single source of every key name in the system.

All keys live under ``aba/<namespace>/`` (namespace: one key chunk such as a robot name, default
``sim0``), so several robots or experiments can share one Zenoh network. Layout, in the spirit of
rmw_zenoh's design notes: any tool can rebuild the graph of live processes from the liveliness
tokens alone, and every service instance answers a status query on its own key.

``KEY_TABLE`` describes each key (pattern, kind, who declares it, message types); ``proto/KEYS.md``
is generated from it (``python -m aba_proto.keys > proto/KEYS.md``; a test checks they agree).
"""

from __future__ import annotations

import re
import sys
from dataclasses import dataclass

PREFIX = "aba"
DEFAULT_NAMESPACE = "sim0"
SERVICES = ("sim", "policy", "detector", "matcher", "expert")
_CHUNK = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_\-]{0,62}$")


def check_chunk(value: str, what: str) -> str:
    """A namespace / service / instance id must be one plain key chunk (no ``/ * $ @ #``)."""
    if not isinstance(value, str) or not _CHUNK.match(value):
        raise ValueError(f"invalid {what} {value!r}: use 1-63 characters of [A-Za-z0-9_-], starting with a letter or digit")
    return value


@dataclass(frozen=True)
class Keys:
    """Key expressions under ``aba/<namespace>``."""

    namespace: str = DEFAULT_NAMESPACE

    def __post_init__(self) -> None:
        check_chunk(self.namespace, "namespace")

    @property
    def root(self) -> str:
        return f"{PREFIX}/{self.namespace}"

    # -- liveliness and status (every service) --
    def alive(self, service: str, instance: str) -> str:
        return f"{self.root}/alive/{check_chunk(service, 'service')}/{check_chunk(instance, 'instance id')}"

    @property
    def alive_all(self) -> str:
        return f"{self.root}/alive/**"

    def alive_of(self, service: str) -> str:
        return f"{self.root}/alive/{check_chunk(service, 'service')}/*"

    def status(self, service: str, instance: str) -> str:
        return f"{self.root}/{check_chunk(service, 'service')}/{check_chunk(instance, 'instance id')}/status"

    @property
    def status_all(self) -> str:
        return f"{self.root}/*/*/status"

    def parse_alive(self, key: str) -> tuple[str, str] | None:
        """``aba/<ns>/alive/<service>/<id>`` → (service, id); None for any other key."""
        parts = str(key).split("/")
        if len(parts) == 5 and parts[0] == PREFIX and parts[1] == self.namespace and parts[2] == "alive":
            return parts[3], parts[4]
        return None

    # -- sim --
    @property
    def sim_reset(self) -> str:
        return f"{self.root}/sim/reset"

    @property
    def sim_action(self) -> str:
        return f"{self.root}/sim/action"

    @property
    def sim_obs(self) -> str:
        return f"{self.root}/sim/obs"

    @property
    def sim_episode(self) -> str:
        return f"{self.root}/sim/episode"

    # -- policy --
    @property
    def policy_encode(self) -> str:
        return f"{self.root}/policy/encode"

    @property
    def policy_act(self) -> str:
        return f"{self.root}/policy/act"

    @property
    def policy_act_from_embeddings(self) -> str:
        return f"{self.root}/policy/act_from_embeddings"

    # -- detector --
    @property
    def detector_score(self) -> str:
        return f"{self.root}/detector/score"

    @property
    def detector_verdict(self) -> str:
        return f"{self.root}/detector/verdict"

    # -- matcher (a pool: one key per worker, found through the workers' liveliness tokens) --
    def matcher_match(self, instance: str) -> str:
        return f"{self.root}/matcher/{check_chunk(instance, 'instance id')}/match"

    # -- expert --
    @property
    def expert_feedback(self) -> str:
        return f"{self.root}/expert/feedback"

    @property
    def expert_log(self) -> str:
        return f"{self.root}/expert/log"


@dataclass(frozen=True)
class KeySpec:
    pattern: str
    kind: str  # "liveliness" | "queryable" | "publisher" | "subscriber"
    declared_by: str
    messages: str
    meaning: str


KEY_TABLE: tuple[KeySpec, ...] = (
    KeySpec("aba/<ns>/alive/<service>/<id>", "liveliness", "every service instance", "—",
            "token held while the instance runs; `<service>` ∈ sim, policy, detector, matcher, expert"),
    KeySpec("aba/<ns>/<service>/<id>/status", "queryable", "every service instance", "(empty) → ServiceStatus",
            "health, uptime, counters, rejected-message counts by reason; bad payloads get ErrorReply"),
    KeySpec("aba/<ns>/sim/reset", "queryable", "sim", "ResetRequest → Observation",
            "start an episode (task, condition, seed); replies with the first observation"),
    KeySpec("aba/<ns>/sim/action", "subscriber", "sim", "ActionChunk",
            "executes the chunk's first `n_execute` targets, one per control step; a chunk whose `start_step` "
            "is not the current step, or for another episode, is refused"),
    KeySpec("aba/<ns>/sim/obs", "publisher", "sim", "Observation", "one per control step, after reset and after each executed target"),
    KeySpec("aba/<ns>/sim/episode", "publisher", "sim", "EpisodeSummary", "at the end of an episode: sub-goals and success"),
    KeySpec("aba/<ns>/policy/encode", "queryable", "policy", "EncodeRequest → EncodeReply",
            "z = E(o) for a batch of observations (the embedding the detector and matcher use)"),
    KeySpec("aba/<ns>/policy/act", "queryable", "policy", "ActRequest → ActReply",
            "an action plan from one observation history (the vanilla policy); the reply carries z"),
    KeySpec("aba/<ns>/policy/act_from_embeddings", "queryable", "policy", "ActFromEmbeddingsRequest → ActReply",
            "plans from B embedding histories in one batched pass (intervention; behaviour modes)"),
    KeySpec("aba/<ns>/detector/score", "queryable", "detector", "Embedding → OODVerdict",
            "nearest-neighbour cosine score of z against the task's ID bank, calibrated threshold λ"),
    KeySpec("aba/<ns>/detector/verdict", "publisher", "detector", "OODVerdict", "every verdict, for monitors"),
    KeySpec("aba/<ns>/matcher/<id>/match", "queryable", "each matcher worker", "MatchRequest → MatchReply",
            "retrieval for one OOD step (aba / policy-embed / dino-embed); one key per worker because a Zenoh `get` "
            "is not load-balanced: callers pick among the live `alive/matcher/<id>` tokens and retry elsewhere "
            "when a worker dies"),
    KeySpec("aba/<ns>/expert/feedback", "queryable", "expert", "FeedbackRequest → FeedbackReply",
            "the robot asks for (refined) correspondence text; after `--timeout` s the reply falls back to the "
            "description in force (or `pass`) with `timed_out`"),
    KeySpec("aba/<ns>/expert/log", "publisher", "expert", "FeedbackRequest, FeedbackReply",
            "every question and answer, for monitors and records"),
)


def keys_markdown() -> str:
    """The KEYS.md document, generated from :data:`KEY_TABLE`."""
    lines = [
        "# Zenoh keys",
        "",
        "Generated by `python -m aba_proto.keys > proto/KEYS.md` from `proto/keys.py`; do not edit by hand.",
        "",
        f"`<ns>` is the namespace (default `{DEFAULT_NAMESPACE}`, flag `--namespace`). Payloads are msgpack",
        "envelopes `{type, v, body}` (see `proto/codec.py`); message classes are in `proto/messages.py`.",
        "",
        "| key expression | kind | declared by | messages | meaning |",
        "|---|---|---|---|---|",
    ]
    for k in KEY_TABLE:
        lines.append(f"| `{k.pattern}` | {k.kind} | {k.declared_by} | {k.messages} | {k.meaning} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.stdout.write(keys_markdown())
