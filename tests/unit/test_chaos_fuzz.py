"""``aba lab chaos``'s fuzz: every malformed payload of every kind is refused by the codec, the targets
are every key of the key table a client sends to, and a fuzz against an in-process service
counts its replies and survives."""

from __future__ import annotations

import json
import os
from collections.abc import Iterator

import numpy as np
import pytest

from aba_lab.chaos.fuzz import fuzz
from aba_lab.chaos.fuzz_keys import FuzzTarget, fuzz_targets
from aba_lab.chaos.fuzz_payloads import KINDS, example_message, malformed_payloads
from aba_lab.chaos.fuzz_send import split_drops
from aba_proto import ActionChunk, Keys, Message, Observation, ProtocolError, decode, registered_types
from aba_proto.keys import KEY_TABLE, SPEC
from aba_runtime.service import Service
from aba_runtime.transport import client_config, free_port, hub_config, open_session

from ..support import wait_alive

REQUESTS: list[type[Message] | None] = sorted(
    {k.request for k in KEY_TABLE if k.kind == "queryable"} | {ActionChunk}, key=lambda c: c.TYPE if c else "")
INSTANCES = [("sim", "sim-0"), ("policy", "policy-0"), ("detector", "detector-0"), ("matcher", "m-a"),
             ("matcher", "m-b"), ("expert", "expert-0")]


def test_the_request_classes_include_a_key_without_payload() -> None:
    assert None in REQUESTS and len(REQUESTS) >= 8


@pytest.mark.parametrize("cls", sorted(registered_types().values(), key=lambda c: c.TYPE), ids=lambda c: c.TYPE)
def test_example_message_is_valid(cls: type[Message]) -> None:
    msg = example_message(cls, np.random.default_rng(0))
    assert type(decode(msg.encode(), cls)) is cls


@pytest.mark.parametrize("cls", REQUESTS, ids=lambda c: c.TYPE if c else "no-payload")
def test_every_kind_and_every_payload_is_refused(cls: type[Message] | None) -> None:
    kinds = []
    for kind, payload in malformed_payloads(np.random.default_rng(7), cls, 200, max_large=1):
        kinds.append(kind)
        assert isinstance(payload, bytes)
        if cls is None:
            assert payload, "a key without a request payload must get non-empty garbage"
        with pytest.raises(ProtocolError):
            decode(payload, cls)
        del payload  # the oversized one is tens of MiB
    assert set(kinds) == set(KINDS)
    assert kinds.count("oversized") == 1


def test_the_kinds_cycle_and_large_payloads_are_bounded() -> None:
    got = [(k, len(p)) for k, p in malformed_payloads(np.random.default_rng(1), Observation, 3 * len(KINDS), max_large=0)]
    assert [k for k, _ in got[: len(KINDS) - 1]] == list(KINDS[:-1])
    assert "oversized" not in {k for k, _ in got}
    assert max(n for _, n in got) < 1 << 20


def test_payloads_are_deterministic_for_a_seed() -> None:
    def run(seed: int) -> list[tuple[str, bytes]]:
        return list(malformed_payloads(np.random.default_rng(seed), ActionChunk, 40, max_large=0))

    assert run(3) == run(3)
    assert run(3) != run(4)


def test_fuzz_targets_cover_every_key_a_client_sends_to() -> None:
    keys = Keys("fz")
    targets = fuzz_targets(keys, ["m-a", "m-b"], INSTANCES)
    assert len({t.key for t in targets}) == len(targets)
    by_key = {t.key: t for t in targets}
    for spec in KEY_TABLE:
        if spec.kind == "queryable" and spec.params == ("service", "id"):
            expected = [keys.expr(spec, service=s, id=i) for s, i in INSTANCES]
        elif spec.params == ("id",):  # one key per matcher worker; a controller's key is not a service's
            expected = [keys.expr(spec, id=i) for i in ("m-a", "m-b")] if spec.pattern.split("/")[2] == "matcher" else []
        elif spec.kind in ("queryable", "subscriber"):
            expected = [keys.expr(spec)]
        else:
            assert not any(t.entry == spec.name for t in targets)
            continue
        for key in expected:
            t = by_key[key]
            assert t.entry == spec.name
            assert t.kind == ("query" if spec.kind == "queryable" else "put")
            assert t.request is (spec.request if spec.kind == "queryable" else spec.messages[0])
    assert by_key[keys.sim_action] == FuzzTarget(keys.sim_action, "put", ActionChunk, "sim", "sim_action")
    assert by_key[keys.matcher_match("m-b")].service == "matcher"
    assert by_key[keys.status("policy", "policy-0")].instance == "policy-0"
    assert fuzz_targets(keys, ["m-a", "m-b"], INSTANCES) == targets


def test_tokens_going_all_at_once_are_the_watching_sessions_own_link() -> None:
    drops = [(10.0, "sim-0"), (10.1, "policy-0"), (10.2, "expert-0"), (30.0, "policy-0"), (50.0, "sim-0")]
    own, session = split_drops(drops, ["sim-0", "policy-0", "expert-0"])
    assert session == 1 and own == {"policy-0": 1, "sim-0": 1}
    own, session = split_drops(drops, ["sim-0"])
    assert session == 0 and own == {"sim-0": 2, "policy-0": 2, "expert-0": 1}


# ------------------------------------------------------------------ against an in-process service


class _Sim(Service):
    """A sim that only has the sim's keys (status, reset, action) and never gets a valid message."""

    name = "sim"

    def setup(self) -> None:
        self.queryable(SPEC.sim_reset, self._reset)
        self.subscriber(SPEC.sim_action, self._act)

    def _reset(self, _msg: Message | None) -> Message:
        raise AssertionError("a malformed reset reached the handler")

    def _act(self, _msg: Message) -> None:
        raise AssertionError("a malformed action reached the handler")


@pytest.fixture
def sim() -> Iterator[tuple[_Sim, str]]:
    port = free_port()
    hub = open_session(hub_config(port))
    svc = _Sim(client_config(f"tcp/127.0.0.1:{port}"), "fzunit", "sim-0")
    svc.start()
    try:
        yield svc, f"tcp/127.0.0.1:{port}"
    finally:
        svc.close()
        hub.close()


def test_fuzz_counts_every_reply_and_the_service_survives(sim: tuple[_Sim, str]) -> None:
    svc, endpoint = sim
    session = open_session(client_config(endpoint))
    try:
        wait_alive(session, svc.keys, "sim", 30)  # its queryables reached the hub before the first query
        targets = [t for t in fuzz_targets(svc.keys, [], [("sim", "sim-0")]) if t.service == "sim"]
        assert {t.entry for t in targets} == {"status", "sim_reset", "sim_action"}
        report = fuzz(session, targets, per_key=30, seed=5, pids={"sim-0": os.getpid()}, timeout_s=10.0,
                      in_flight=4, progress=False, max_large=0, settle_s=0.5)
    finally:
        session.close()
    doc = json.loads(json.dumps(report.to_json()))
    assert doc["per_key"] == 30 and doc["seed"] == 5 and doc["sent"] == 90
    assert set(doc["kinds"]) == set(KINDS) - {"oversized"}
    reset = doc["targets"][svc.keys.sim_reset]
    assert reset["sent"] == 30 and reset["accepted"] == 0
    assert sum(reset["error_codes"].values()) == 30 and reset["error_codes"].get("protocol", 0) > 0
    status = doc["targets"][svc.keys.status("sim", "sim-0")]
    assert status["accepted"] + sum(status["error_codes"].values()) == 30  # every status query answered
    action = doc["targets"][svc.keys.sim_action]
    assert action["kind"] == "put" and action["sent"] == 30 and action["send_errors"] == 0
    me = doc["instances"]["sim-0"]
    assert me["alive"] and me["pid"] == os.getpid() and me["pid_after"] == os.getpid()
    assert me["rss_before_mb"] > 0 and me["rss_after_mb"] > 0 and me["growth_mb"] is not None
    assert me["anon_after_mb"] > 0 and me["anon_growth_mb"] is not None and me["shmem_growth_mb"] is not None
    assert me["rejected_after"] >= me["rejected_before"] + reset["error_codes"]["protocol"]
    assert doc["all_alive"] and me["liveliness_drops"] == 0 and not reset["abandoned"]
    for t in doc["targets"].values():
        assert sum(sum(c.values()) for c in t["by_payload"].values()) == t["sent"]


def test_a_key_nobody_serves_is_given_up_soon(sim: tuple[_Sim, str]) -> None:
    svc, endpoint = sim
    session = open_session(client_config(endpoint))
    keys = svc.keys
    targets = [FuzzTarget(keys.detector_score, "query", SPEC.detector_score.request, "detector", "detector_score"),
               FuzzTarget(keys.expr(SPEC.sim_action).replace("/sim/", "/nosuch/"), "put", ActionChunk, "nosuch")]
    try:
        report = fuzz(session, targets, per_key=50, seed=1, pids={}, timeout_s=0.5, in_flight=4, progress=False,
                      max_large=0, settle_s=0.0)
    finally:
        session.close()
    score, put = (report.to_json()["targets"][t.key] for t in targets)
    assert score["abandoned"] and 1 <= score["sent"] <= 5 and score["unavailable"] == score["sent"]
    assert put["abandoned"] and put["sent"] == 0
    assert len(score["outages_s"]) == len(put["outages_s"]) == 1
