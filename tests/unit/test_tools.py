"""The operator tools without Zenoh: the recording writer and reader (round trip, write errors,
bad files), the Foxglove decoded channels, and the monitor's state."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import NonSeekingReader, SeekingReader
from typer.testing import CliRunner

from aba.tools.foxglove_schemas import decode_for_foxglove
from aba.tools.monitor import STEP_LIMITS, MonitorState, sparkline
from aba.tools.recording import RecordingError
from aba.tools.recording_reader import iter_raw, load_recording
from aba.tools.recording_writer import RecordingWriter, RecordWriteError
from aba_proto import (
    ActionChunk,
    EpisodeSummary,
    FeedbackReply,
    FeedbackRequest,
    Keys,
    Observation,
    OODVerdict,
    ServiceStatus,
)

KEYS = Keys("unit")


def _obs(step: int, rng: np.random.Generator, size: int = 32) -> Observation:
    return Observation("ep1", step, 0.1 * step, proprio=rng.random(10, dtype=np.float32),
                       images={"front": rng.integers(0, 255, (size, size, 3), dtype=np.uint8),
                               "wrist": rng.integers(0, 255, (size, size, 3), dtype=np.uint8)},
                       segmentation={"front": rng.integers(0, 6, (size, size), dtype=np.uint8)},
                       task="sweep-trash", condition="doritos")


def _traffic(n: int = 40, size: int = 32) -> list[tuple[str, bytes]]:
    """n steps of observations, actions, verdicts, expert log and garbage, in publication order."""
    rng = np.random.default_rng(0)
    out: list[tuple[str, bytes]] = []
    for i in range(n):
        out.append((KEYS.sim_obs, _obs(i, rng, size).encode()))
        out.append((KEYS.sim_action, ActionChunk("ep1", i, actions=rng.random((8, 10), dtype=np.float32),
                                                 source="aba").encode()))
        out.append((KEYS.detector_verdict, OODVerdict("ep1", i, 0.01 * i, 0.2, i > 20).encode()))
        if i % 10 == 0:
            out.append((KEYS.expert_log, FeedbackRequest(f"q{i}", "ep1", i, "sweep-trash", "no-description",
                                                         labels=["doritos"]).encode()))
            out.append((KEYS.expert_log, FeedbackReply(f"q{i}", "match doritos with m&ms", "oracle").encode()))
            out.append((KEYS.expert_log, b"\x00 not msgpack"))
    out.append((KEYS.sim_episode, EpisodeSummary("ep1", "sweep-trash", "doritos", 1, n, {"A": True, "B": False},
                                                 False).encode()))
    return out


def _write(path: Path, traffic: list[tuple[str, bytes]], **kw) -> RecordingWriter:
    w = RecordingWriter(path, metadata={"namespace": "unit"}, chunk_bytes=64 * 1024, **kw)
    for i, (key, payload) in enumerate(traffic):
        w.add(key, payload, 1_000_000_000 + i * 1_000_000)
    return w


def test_round_trip_keeps_exact_bytes_in_order_and_an_independent_reader_validates(tmp_path: Path) -> None:
    traffic = _traffic()
    out = tmp_path / "r.mcap"
    w = _write(out, traffic)
    w.close()
    assert w.stats.undecodable == {KEYS.expert_log: 4} and w.stats.messages == len(traffic)
    assert [(k, p) for _t, k, p in iter_raw(out)] == traffic
    rec = load_recording(out)
    assert rec.indexed and rec.namespace == "unit"
    raw = {c.key: c.count for c in rec.raw_channels}
    assert raw == {k: sum(1 for kk, _ in traffic if kk == k) for k in raw}
    topics = {c.topic for c in rec.channels.values() if c.kind == "decoded"}
    assert {"/unit/sim/obs/front/image", "/unit/sim/obs/wrist/image", "/unit/sim/obs/front/segmentation",
            "/unit/sim/proprio", "/unit/sim/action", "/unit/detector/verdict", "/unit/expert/log",
            "/unit/sim/episode"} <= topics
    end = rec.metadata["aba.recording.end"]
    assert json.loads(end["undecodable"]) == {KEYS.expert_log: 4}
    with out.open("rb") as f:  # the mcap library, through the index, checking every chunk's CRC
        reader = SeekingReader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == rec.messages
        assert sum(1 for _ in reader.iter_messages()) == rec.messages
    with out.open("rb") as f:  # and linearly, checking the data section's CRC too
        assert sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages()) == rec.messages


def test_foxglove_images_are_pngs_of_the_cameras(tmp_path: Path) -> None:
    obs = _obs(3, np.random.default_rng(1))
    out = {topic: (schema, json.loads(data)) for topic, schema, data in decode_for_foxglove(KEYS.sim_obs, obs, 5 * 10**9 + 7)}
    schema, img = out["/unit/sim/obs/front/image"]
    assert schema == "foxglove.CompressedImage" and img["format"] == "png" and img["timestamp"] == {"sec": 5, "nsec": 7}
    import base64

    back = cv2.imdecode(np.frombuffer(base64.b64decode(img["data"]), np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
    assert np.array_equal(back, obs.images["front"])
    _, prop = out["/unit/sim/proprio"]
    assert prop["step"] == 3 and len(prop["pos"]) == 3 and len(prop["rot6d"]) == 6


def test_the_live_foxglove_server_decodes_like_the_recorder_and_only_what_is_watched() -> None:
    from aba.tools.foxglove_live import FoxgloveBridge

    rng = np.random.default_rng(2)
    obs = [_obs(i, rng).encode() for i in range(3)]
    bridge = FoxgloveBridge(port=0, image_hz=0.0, rescan_s=60.0)  # an ephemeral port on 127.0.0.1
    try:
        assert bridge.url == f"ws://127.0.0.1:{bridge.port}" and bridge.port > 0
        assert bridge.publish(KEYS.sim_obs, obs[0], 10**9) == 4  # 2 images, 1 segmentation, the proprioception
        expected = {topic for topic, _s, _d in decode_for_foxglove(KEYS.sim_obs, _obs(0, rng), 10**9)}
        assert set(bridge.stats()["channels"]) == expected
        assert bridge.publish(KEYS.sim_obs, obs[1], 2 * 10**9) == 0  # advertised, nobody subscribed: not decoded
        assert bridge.publish(KEYS.expert_log, b"\x00 not msgpack", 10**9) == 0
        assert bridge.stats()["undecodable"] == {KEYS.expert_log: 1}
    finally:
        bridge.close()


def test_a_write_error_leaves_a_valid_file_up_to_the_last_chunk(tmp_path: Path) -> None:
    traffic = _traffic(80, size=64)
    out = tmp_path / "full.mcap"
    with pytest.raises(RecordWriteError, match=r"full\.mcap failed after \d+ messages: No space left.*valid MCAP"):
        _write(out, traffic, fail_after=300_000)
    rec = load_recording(out)
    assert not rec.indexed and 0 < sum(c.count for c in rec.raw_channels) < len(traffic)
    got = [(k, p) for _t, k, p in iter_raw(out)]
    assert got == traffic[: len(got)]  # a prefix: nothing reordered or torn
    with out.open("rb") as f:
        assert sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages()) == rec.messages


def _valid(tmp_path: Path) -> Path:
    out = tmp_path / "ok.mcap"
    _write(out, _traffic(30, size=48)).close()
    return out


def _foreign_mcap(path: Path) -> Path:
    from mcap.writer import Writer

    with path.open("wb") as f:
        w = Writer(f)
        w.start()
        ch = w.register_channel("/chatter", "json", 0)
        w.add_message(ch, log_time=1, data=b"{}", publish_time=1)
        w.finish()
    return path


def _file(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


BAD_FILES = {
    "missing": (lambda d, ok: d / "missing.mcap", "no such file"),
    "empty": (lambda d, ok: _file(d / "empty.mcap", b""), "not an MCAP file"),
    "png": (lambda d, ok: _file(d / "x.png", b"\x89PNG\r\n\x1a\n" + bytes(100)), "not an MCAP file"),
    "truncated": (lambda d, ok: _file(d / "t.mcap", ok.read_bytes()[: ok.stat().st_size // 2]), "truncated"),
    "foreign": (lambda d, ok: _foreign_mcap(d / "ros.mcap"), "not a recording of `aba record`"),
}


@pytest.mark.parametrize(("make", "problem"), list(BAD_FILES.values()), ids=list(BAD_FILES))
def test_bad_files_get_an_error_naming_the_file_and_the_problem(tmp_path: Path, make, problem: str) -> None:
    path = make(tmp_path, _valid(tmp_path))
    with pytest.raises(RecordingError, match=problem) as err:
        load_recording(path)
    assert str(path) in str(err.value)


def test_a_flipped_byte_inside_a_chunk_is_found(tmp_path: Path) -> None:
    ok = _valid(tmp_path)
    data = bytearray(ok.read_bytes())
    data[len(data) // 3] ^= 0xFF  # inside the data section (compressed chunk payload)
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match=r"flipped\.mcap: corrupt"):
        load_recording(bad)


def test_replay_and_inspect_exit_2_on_a_bad_file(tmp_path: Path) -> None:
    from aba.cli.main import app

    bad = tmp_path / "t.mcap"
    bad.write_bytes(_valid(tmp_path).read_bytes()[:-20])
    runner = CliRunner()
    for argv in (["replay", "--inspect", str(bad)], ["replay", str(bad)]):
        res = runner.invoke(app, argv)
        assert res.exit_code == 2, res.output
        assert str(bad) in res.output and "truncated" in res.output
    ok = _valid(tmp_path)
    res = runner.invoke(app, ["replay", "--inspect", "--json", str(ok)])
    assert res.exit_code == 0, res.output
    info = json.loads(res.output)
    assert info["indexed"] and any(c["topic"] == KEYS.sim_obs and c["messages"] == 30 for c in info["channels"])


# ---------------------------------------------------------------------- the monitor's state


def test_monitor_state_builds_the_graph_the_traffic_and_the_episode() -> None:
    st = MonitorState(KEYS, window=5.0)
    st.on_alive("sim", "sim-0", True, now=100.0)
    st.on_alive("matcher", "matcher-0", True, now=100.0)
    stats = {"served:match": 10.0, "served_s:match": 0.5, "served_mean_ms:match": 50.0}
    st.on_status(ServiceStatus("matcher", "matcher-0", "ready", 42, 3.0, stats=stats), now=101.0)
    st.on_status(ServiceStatus("matcher", "matcher-0", "ready", 42, 4.0,
                               stats={**stats, "served:match": 14.0}, rejected={"bad": 2}), now=103.0)
    for i, (key, payload) in enumerate(_traffic(30)):
        st.on_sample(key, payload, now=101.0 + i * 0.01)
    st.on_alive("sim", "sim-0", False, now=104.0)
    snap = st.snapshot(now=104.0)
    inst = {s["instance"]: s for s in snap["services"]}
    assert not inst["sim-0"]["alive"] and inst["sim-0"]["gone_at"] == 104.0 and snap["live"] == 1
    m = inst["matcher-0"]
    assert m["load_per_s"] == {"match": 2.0} and m["busy"] == {"match": 0.1} and m["rejected"] == {"bad": 2}
    assert m["since"] == pytest.approx(99.0)
    ep = snap["episode"]
    assert ep["task"] == "sweep-trash" and ep["condition"] == "doritos" and ep["method"] == "aba"
    assert ep["step"] == 30 and ep["limit"] == 80 and ep["done"] and ep["subgoals"] == {"A": True, "B": False}
    assert ep["ood_score"] == pytest.approx(0.29) and ep["threshold"] == 0.2 and ep["is_ood"]
    assert ep["interventions"] == 8  # chunks 22..29: sent after an OOD verdict (the verdict of step 21 on)
    assert [q["answer"] for q in ep["expert"]] == ["match doritos with m&ms"] * 3
    keys = {k["key"]: k for k in snap["keys"]}
    assert keys[KEYS.sim_obs]["messages"] == 30 and keys[KEYS.sim_obs]["rate_hz"] > 0
    assert snap["undecodable"] == {KEYS.expert_log: 3}
    json.dumps(snap)  # JSON-ready


def test_a_gone_instance_that_comes_back_is_live_again() -> None:
    st = MonitorState(KEYS)
    st.on_alive("expert", "expert-0", True, now=1.0)
    st.on_alive("expert", "expert-0", False, now=2.0)
    st.on_alive("expert", "expert-0", True, now=3.0)
    (s,) = st.snapshot(now=4.0)["services"]
    assert s["alive"] and s["gone_at"] is None and s["since"] == 3.0


def test_step_limits_are_the_simulators() -> None:
    from services.sim.tasks import ObjectInCup, SweepTrash

    assert {t.name: t.max_steps for t in (SweepTrash, ObjectInCup)} == STEP_LIMITS


def test_sparkline_scales_to_the_values_and_the_threshold() -> None:
    assert sparkline([0.0, 1.0], threshold=0.5) == "▁█"
    assert len(sparkline([0.1] * 100, width=40)) == 40 and sparkline([]) == ""


def test_background_decoding_writes_the_same_decoded_channels(tmp_path: Path) -> None:
    traffic = _traffic()
    sync, bg = tmp_path / "sync.mcap", tmp_path / "bg.mcap"
    _write(sync, traffic).close()
    w = _write(bg, traffic, background=True, decode_queue=len(traffic))
    w.close()
    assert w.stats.decoded_dropped == 0 and w.stats.undecodable == {KEYS.expert_log: 4}

    def decoded(path: Path) -> dict[str, list[bytes]]:
        with path.open("rb") as f:
            out: dict[str, list[bytes]] = {}
            for _s, ch, m in SeekingReader(f, validate_crcs=True).iter_messages(log_time_order=False):
                if ch.metadata.get("aba.kind") == "decoded":
                    out.setdefault(ch.topic, []).append(m.data)
            return out

    assert decoded(bg) == decoded(sync)  # the same messages, in the same order per channel
    assert [(k, p) for _t, k, p in iter_raw(bg)] == traffic


def test_background_decoding_that_falls_behind_drops_decoded_forms_never_raw(tmp_path: Path) -> None:
    import threading

    traffic = _traffic(20)
    gate = threading.Event()
    out = tmp_path / "behind.mcap"
    w = RecordingWriter(out, metadata={"namespace": "unit"}, background=True, decode_queue=2)
    real = w._decoder

    def slow(key: str, payload: bytes, t_ns: int, images: bool = True) -> list:
        gate.wait(10)  # the decoding thread is stuck until every payload has arrived
        return real(key, payload, t_ns, images)

    w._decoder = slow  # type: ignore[assignment]
    for i, (key, payload) in enumerate(traffic):
        w.add(key, payload, 1_000_000_000 + i * 1_000_000)
    gate.set()
    w.close()
    assert w.stats.messages == len(traffic)
    assert 0 < w.stats.decoded_dropped <= len(traffic) - 2
    assert [(k, p) for _t, k, p in iter_raw(out)] == traffic
    rec = load_recording(out)
    assert json.loads(rec.metadata["aba.recording.end"]["decoded_dropped"]) == w.stats.decoded_dropped


def test_the_recorder_writes_the_samples_delivered_after_undeclare(tmp_path: Path) -> None:
    """Zenoh runs a Python callback on a thread of its own, fed by a queue: samples received before
    the stop still reach the callback after ``undeclare()`` returns, and then the handler is dropped.
    The recorder writes every one of them before it closes the file."""
    import threading
    from types import SimpleNamespace

    from aba.tools.recorder import Recorder

    traffic = _traffic(20)
    release = threading.Event()

    class _Subscriber:
        def __init__(self, handler) -> None:
            self.handler = handler

        def undeclare(self) -> None:  # like zenoh: the queued samples are delivered afterwards
            def deliver() -> None:
                release.wait(10)
                for key, payload in traffic:
                    self.handler(SimpleNamespace(key_expr=key, payload=SimpleNamespace(to_bytes=lambda p=payload: p)))
                self.handler.drop()

            threading.Thread(target=deliver, daemon=True).start()
            release.set()

    class _Session:
        def declare_subscriber(self, pattern: str, handler) -> _Subscriber:
            return _Subscriber(handler)

    out = tmp_path / "late.mcap"
    result = Recorder(_Session(), f"{KEYS.root}/**", out, decoded=False).run(lambda: True)
    assert result.reason == "signal" and result.stats.messages == len(traffic)
    assert [(k, p) for _t, k, p in iter_raw(out)] == traffic
