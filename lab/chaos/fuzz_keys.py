"""The keys ``aba lab chaos``'s fuzz sends to: :func:`fuzz_targets` resolves every queryable and
subscriber entry of ``aba_proto.keys.KEY_TABLE`` under one namespace into targets (:class:`FuzzTarget`,
one per matcher worker and per instance status key; ``sim/action`` as puts). Kept apart from the
payloads and the sending: it reads only the key table, so a new key is fuzzed without a change here.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from aba_proto import Keys, Message
from aba_proto.keys import KEY_TABLE, KeySpec


@dataclass(frozen=True)
class FuzzTarget:
    """One key to fuzz: ``kind`` ``query`` (a queryable) or ``put`` (a subscriber); ``request`` its
    payload class (None: none expected); ``entry`` its KEY_TABLE name; ``reply`` a query's reply class."""

    key: str
    kind: str
    request: type[Message] | None
    service: str
    entry: str = ""
    reply: type[Message] | None = None

    @property
    def instance(self) -> str:
        """The instance a status key belongs to (``aba/<ns>/<service>/<id>/status``), else ``""``."""
        return self.key.split("/")[-2] if self.entry == "status" else ""


def _param_sets(spec: KeySpec, matcher_ids: Sequence[str],
                instances: Sequence[tuple[str, str]]) -> list[tuple[str, dict[str, str]]]:
    """(service, parameters) of each key the entry resolves to."""
    if not spec.params:
        return [(spec.pattern.split("/")[2], {})]
    if set(spec.params) == {"service", "id"}:
        return [(s, {"service": s, "id": i}) for s, i in instances]
    if spec.params == ("id",):
        service = spec.pattern.split("/")[2]
        ids = matcher_ids if service == "matcher" else [i for s, i in instances if s == service]
        return [(service, {"id": i}) for i in ids]
    raise ValueError(f"fuzz_targets does not know how to fill the parameters {spec.params} of key {spec.name}")


def fuzz_targets(keys: Keys, matcher_ids: Sequence[str], instances: Sequence[tuple[str, str]]) -> list[FuzzTarget]:
    """Every key a client can send to under ``keys``' namespace: each queryable of KEY_TABLE (one
    per matcher worker in ``matcher_ids``, one status key per (service, instance id) in
    ``instances``) as a query, each subscriber key as a put."""
    out = []
    for spec in KEY_TABLE:
        if spec.kind not in ("queryable", "subscriber"):
            continue
        kind = "query" if spec.kind == "queryable" else "put"
        request = spec.request if kind == "query" else spec.messages[0]
        for service, params in _param_sets(spec, matcher_ids, instances):
            out.append(FuzzTarget(keys.expr(spec, **params), kind, request, service, spec.name, spec.reply))
    return out
