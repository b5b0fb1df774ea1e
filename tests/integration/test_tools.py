"""The operator tools against real Zenoh sessions on loopback: `aba monitor --once --json` on a
system running an ABA episode, `aba record` of that episode (SIGINT → a valid indexed MCAP file),
`aba replay` into a fresh hub (byte-identical payloads, in order, per key), the monitor's
read-only session, the recorder's SIGTERM, --max-mb and write-error endings, and `aba monitor
--foxglove` serving a camera image to a WebSocket client."""

from __future__ import annotations

import base64
import contextlib
import json
import os
import select
import signal
import struct
import subprocess
import sys
import threading
import time
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import zenoh
from mcap.reader import NonSeekingReader, SeekingReader

from aba.loop.rollout import run_episode
from aba.tools.monitor import Monitor
from aba.tools.recording_reader import iter_raw, load_recording
from aba_proto import SERVICES, Keys, Observation
from aba_runtime.clients import SimClient
from aba_runtime.launcher import Launcher
from aba_runtime.pool import MatcherPool
from aba_runtime.transport import client_config, free_port, hub_config, open_session, tcp_endpoint

from ..conftest import ROOT

ABA = [sys.executable, "-m", "aba"]
TASK, CONDITION, SEED = "sweep-trash", "doritos", 1000  # OOD: the loop asks the expert and intervenes


def _line(proc: subprocess.Popen, contains: str, timeout: float = 60.0) -> str:
    """Wait (bounded) for a line of ``proc``'s stderr that contains ``contains``."""
    assert proc.stderr is not None
    deadline = time.monotonic() + timeout
    seen = []
    while time.monotonic() < deadline:
        ready, _, _ = select.select([proc.stderr], [], [], 0.2)
        if ready:
            line = proc.stderr.readline()
            if contains in line:
                return line
            seen.append(line)
            if not line and proc.poll() is not None:
                break
    raise AssertionError(f"no line with {contains!r} within {timeout} s (rc {proc.poll()}): {''.join(seen)[-2000:]}")


def _raw_written(path: Path) -> int:
    """How many raw messages the complete chunks of a recording in progress hold (the recorder
    writes a chunk at least every --flush-s): what it has received and written so far."""
    from mcap.records import Channel
    from mcap.records import Message as McapMessage
    from mcap.stream_reader import StreamReader

    raw: set[int] = set()
    n = 0
    with contextlib.suppress(Exception), path.open("rb") as f:  # the file ends inside a record
        for r in StreamReader(f, validate_crcs=True).records:
            if isinstance(r, Channel) and dict(r.metadata).get("aba.kind") == "raw":
                raw.add(r.id)
            elif isinstance(r, McapMessage) and r.channel_id in raw:
                n += 1
    return n


def _until_written(path: Path, n: int, timeout: float = 60.0) -> None:
    """Wait (bounded) until the recorder has written ``n`` raw messages to ``path``: every one
    published has reached it, none is still on its way when it is stopped."""
    deadline = time.monotonic() + timeout
    while (got := _raw_written(path)) < n:
        assert time.monotonic() < deadline, f"{path}: {got} of {n} messages written within {timeout:.0f} s"
        time.sleep(0.1)


def _stop(proc: subprocess.Popen) -> None:
    """End a process this test started, by its pid."""
    if proc.poll() is None:
        proc.kill()
        proc.wait(10)


SHIPPED = {"preload": (TASK,)}


@pytest.fixture(scope="module")
def episode(shipped_system: Launcher, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """One ABA episode with a recorder and a monitor attached, and a test subscriber as the
    reference of what went over the wire."""
    out = tmp_path_factory.mktemp("rec") / "episode.mcap"
    ep, ns, keys = shipped_system.endpoint, shipped_system.namespace, shipped_system.keys
    wire: dict[str, list[bytes]] = defaultdict(list)
    session = open_session(client_config(ep))
    warm = SimClient(session, keys, timeout=180)  # the sim builds (and caches) the scene before anything watches
    warm.reset("warm-up", TASK, CONDITION, SEED)
    warm.close()
    spy = session.declare_subscriber(f"{keys.root}/**", lambda s: wire[str(s.key_expr)].append(s.payload.to_bytes()))
    recorder = subprocess.Popen([*ABA, "record", "--out", str(out), "--connect", ep, "--namespace", ns, "--json"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    monitor = None
    try:
        _line(recorder, "recording")
        monitor = subprocess.Popen([*ABA, "monitor", "--once", "--json", "--window", "8", "--connect", ep,
                                    "--namespace", ns], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                   cwd=ROOT)
        _line(monitor, "listening")
        pool = MatcherPool(session, keys)
        try:
            pool.wait_for(1, timeout=30)
            rec = run_episode(session, keys, TASK, CONDITION, SEED, "aba", pool=pool, timeout=30)
        finally:
            pool.close()
        mon_out, mon_err = monitor.communicate(timeout=60)
        _until_written(out, sum(len(v) for v in wire.values()))  # the last samples reached the recorder
        os.kill(recorder.pid, signal.SIGINT)
        rec_out, rec_err = recorder.communicate(timeout=60)
    finally:
        for p in (recorder, monitor):
            if p is not None:
                _stop(p)
        spy.undeclare()
        session.close()
    return {"out": out, "wire": dict(wire), "record": rec, "monitor": (monitor.returncode, mon_out, mon_err),
            "recorder": (recorder.returncode, rec_out, rec_err), "keys": keys}


def test_monitor_once_json_shows_every_service_and_the_episode(episode: dict[str, Any]) -> None:
    rc, out, err = episode["monitor"]
    assert rc == 0, err[-2000:]
    snap = json.loads(out)
    services = {s["instance"]: s for s in snap["services"]}
    assert set(services) == {f"{n}-0" for n in SERVICES}
    assert all(s["alive"] and s["state"] == "ready" and s["pid"] for s in services.values()), services
    assert services["policy-0"]["served"], "the policy's served counts come from its status"
    ep = snap["episode"] or snap["previous_episode"]
    assert ep is not None, snap
    assert ep["task"] == TASK and ep["condition"] == CONDITION and ep["method"] == "aba"
    assert ep["step"] > 0 and ep["limit"] == 80
    assert ep["ood_score"] is not None and ep["threshold"] is not None and ep["ood_scores"]
    keys = {k["key"]: k for k in snap["keys"]}
    obs = keys[episode["keys"].sim_obs]
    assert obs["messages"] > 0 and obs["bytes"] > 0


def test_an_interrupted_recording_is_a_valid_indexed_mcap_file(episode: dict[str, Any]) -> None:
    rc, out, err = episode["recorder"]
    assert rc == 0, err[-2000:]
    result = json.loads(out)
    assert result["reason"] == "signal" and result["messages"] > 0 and result["dropped"] == 0
    path = episode["out"]
    with path.open("rb") as f:  # the mcap library: the index (summary) and every chunk's CRC
        reader = SeekingReader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes
        n = sum(1 for _ in reader.iter_messages())
        assert n == summary.statistics.message_count > 0
    with path.open("rb") as f:  # linearly: the data section's CRC as well
        assert sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages()) == n
    rec = load_recording(path)
    assert rec.indexed and rec.namespace == episode["keys"].namespace
    decoded = {c.topic for c in rec.channels.values() if c.kind == "decoded"}
    root = "/" + episode["keys"].namespace
    assert {f"{root}/sim/obs/front/image", f"{root}/detector/verdict", f"{root}/sim/episode"} <= decoded


def _per_key(path: Path) -> dict[str, list[bytes]]:
    out: dict[str, list[bytes]] = defaultdict(list)
    for _t, key, payload in iter_raw(path):
        out[key].append(payload)
    return dict(out)


def test_the_recording_holds_what_went_over_the_wire(episode: dict[str, Any]) -> None:
    recorded, wire, keys = _per_key(episode["out"]), episode["wire"], episode["keys"]
    assert {keys.sim_obs, keys.sim_action, keys.detector_verdict, keys.sim_episode, keys.expert_log} <= set(recorded)
    assert episode["record"].feedback_requests >= 1
    for key, payloads in wire.items():
        assert recorded.get(key) == payloads, key


def test_replay_into_a_fresh_hub_delivers_byte_identical_payloads_in_order(episode: dict[str, Any]) -> None:
    recorded = _per_key(episode["out"])
    expected = {k.replace(f"aba/{episode['keys'].namespace}/", "aba/fresh/"): v for k, v in recorded.items()}
    total = sum(len(v) for v in expected.values())
    port = free_port()
    hub = open_session(hub_config(port))
    got: dict[str, list[bytes]] = defaultdict(list)
    session = open_session(client_config(tcp_endpoint("127.0.0.1", port)))
    sub = session.declare_subscriber("aba/fresh/**", lambda s: got[str(s.key_expr)].append(s.payload.to_bytes()))
    try:
        res = subprocess.run([*ABA, "replay", str(episode["out"]), "--connect", tcp_endpoint("127.0.0.1", port),
                              "--namespace", "fresh", "--rate", "5", "--json"], capture_output=True, text=True,
                             timeout=300, cwd=ROOT)
        assert res.returncode == 0, res.stderr[-2000:]
        assert json.loads(res.stdout)["messages"] == total
        deadline = time.monotonic() + 60  # the subscriber's callback thread may lag on a busy machine
        while sum(len(v) for v in got.values()) < total and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        sub.undeclare()
        session.close()
        hub.close()
    assert dict(got) == expected


class _Recording:
    """Wraps a session and notes every declaration and operation made through it."""

    def __init__(self, session: zenoh.Session) -> None:
        self._session, self.calls = session, []

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self._session, name)

        def call(*args: Any, **kw: Any) -> Any:
            self.calls.append((name, str(args[0]) if args else ""))
            return attr(*args, **kw)

        return call if callable(attr) else attr

    def liveliness(self) -> Any:
        outer, live = self, self._session.liveliness()

        class _Live:
            def __getattr__(self, name: str) -> Any:
                attr = getattr(live, name)

                def call(*args: Any, **kw: Any) -> Any:
                    outer.calls.append((f"liveliness.{name}", str(args[0]) if args else ""))
                    return attr(*args, **kw)

                return call

        return _Live()


def test_the_monitor_declares_no_publisher_and_sends_nothing(shipped_system: Launcher) -> None:
    keys = shipped_system.keys
    watcher = open_session(client_config(shipped_system.endpoint))
    samples: list[str] = []
    queries: list[str] = []
    w_sub = watcher.declare_subscriber(f"{keys.root}/**", lambda s: samples.append(str(s.key_expr)))
    w_q = watcher.declare_queryable(f"{keys.root}/**", lambda q: queries.append(str(q.key_expr)))  # answers nothing
    session = open_session(client_config(shipped_system.endpoint))
    spy = _Recording(session)
    try:
        mon = Monitor(spy, keys, window=1.0, status_timeout=2.0)
        for _ in range(3):
            assert mon.poll_status() == len(SERVICES)
        snap = mon.state.snapshot()
        mon.close()
    finally:
        session.close()
        w_sub.undeclare()
        w_q.undeclare()
        watcher.close()
    assert {i["instance"] for i in snap["services"]} == {f"{n}-0" for n in SERVICES}
    names = {name for name, _ in spy.calls}
    assert names == {"liveliness.declare_subscriber", "declare_subscriber", "get"}, spy.calls
    assert {key for name, key in spy.calls if name == "get"} == {keys.status_all}
    assert samples == []  # nothing published (the system is idle)
    assert queries and set(queries) == {keys.status_all}


# ---------------------------------------------------------------------- recorder endings, on a bare hub


@pytest.fixture
def hub() -> Iterator[tuple[str, zenoh.Session]]:
    port = free_port()
    router = open_session(hub_config(port))
    ep = tcp_endpoint("127.0.0.1", port)
    session = open_session(client_config(ep))
    yield ep, session
    session.close()
    router.close()


def _burst(session: zenoh.Session, keys: Keys, n: int, size: int = 96, until: subprocess.Popen | None = None) -> int:
    """Publish up to ``n`` observations (stop early once ``until`` has exited); how many were sent."""
    rng = np.random.default_rng(0)
    pub = session.declare_publisher(keys.sim_obs, congestion_control=zenoh.CongestionControl.BLOCK)
    # the recorder says "recording" once it has declared its subscriber; the hub may not have that
    # declaration yet, and what it publishes before then reaches nobody: wait until it matches
    deadline = time.monotonic() + 30
    while not pub.matching_status.matching:
        assert time.monotonic() < deadline, "no subscriber matched the burst's key within 30 s"
        time.sleep(0.01)
    img = {"front": rng.integers(0, 255, (size, size, 3), dtype=np.uint8)}
    for i in range(n):
        if until is not None and until.poll() is not None:
            return i
        pub.put(Observation("e", i, 0.1 * i, proprio=np.zeros(10, np.float32), images=img).encode())
        time.sleep(0.005)
    pub.undeclare()
    return n


def _record(ep: str, ns: str, out: Path, *flags: str, cmd: list[str] = ABA) -> subprocess.Popen:
    p = subprocess.Popen([*cmd, "record", "--out", str(out), "--connect", ep, "--namespace", ns, "--json", *flags],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    _line(p, "recording")
    return p


def test_sigterm_closes_an_indexed_file(hub: tuple[str, zenoh.Session], tmp_path: Path) -> None:
    ep, session = hub
    ns = "sigterm"
    p = _record(ep, ns, tmp_path / "t.mcap")
    try:
        _burst(session, Keys(ns), 50)
        _until_written(tmp_path / "t.mcap", 50)  # all 50 received (none in flight when the signal lands)
        os.kill(p.pid, signal.SIGTERM)
        out, err = p.communicate(timeout=60)
    finally:
        _stop(p)
    assert p.returncode == 0, err[-2000:]
    assert json.loads(out)["messages"] == 50
    rec = load_recording(tmp_path / "t.mcap")
    assert rec.indexed and sum(c.count for c in rec.raw_channels) == 50


def test_max_mb_ends_the_recording_with_a_valid_file(hub: tuple[str, zenoh.Session], tmp_path: Path) -> None:
    ep, session = hub
    ns = "maxmb"
    p = _record(ep, ns, tmp_path / "m.mcap", "--max-mb", "0.5", "--no-decoded", "--flush-s", "0.1")
    try:
        _burst(session, Keys(ns), 2000, until=p)  # ~28 kB each: well past 0.5 MB
        out, err = p.communicate(timeout=60)
    finally:
        _stop(p)
    assert p.returncode == 0, err[-2000:]
    assert json.loads(out)["reason"] == "max-mb"
    rec = load_recording(tmp_path / "m.mcap")
    assert rec.indexed and rec.size < 0.5e6 + (1 << 20) + 100_000  # within one chunk of the bound


#: `aba` with a 400 kB limit on the size of the files it writes (Python ignores SIGXFSZ: a write past
#: it fails with EFBIG, as a full disk fails with ENOSPC)
ABA_SMALL_FILES = [sys.executable, "-c", "import resource, sys; resource.setrlimit(resource.RLIMIT_FSIZE, "
                   "(400_000, 400_000)); from aba.cli.main import main; sys.argv[0] = 'aba'; main()"]


def test_a_write_error_stops_the_recorder_with_a_clear_error_and_a_valid_file(hub: tuple[str, zenoh.Session],
                                                                              tmp_path: Path) -> None:
    ep, session = hub
    ns = "full"
    out = tmp_path / "full.mcap"
    p = _record(ep, ns, out, "--flush-s", "0.1", cmd=ABA_SMALL_FILES)
    try:
        _burst(session, Keys(ns), 2000, until=p)
        stdout, err = p.communicate(timeout=60)
    finally:
        _stop(p)
    assert p.returncode == 1, err[-2000:]
    assert f"writing {out} failed" in err and "File too large" in err and "valid MCAP file" in err
    assert json.loads(stdout)["reason"] == "write-error"
    rec = load_recording(out)
    assert not rec.indexed and sum(c.count for c in rec.raw_channels) > 0
    with out.open("rb") as f:
        assert sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages()) == rec.messages


# ---------------------------------------------------------------------- aba monitor --foxglove


def _advertised(ws: Any, topic: str, timeout: float) -> dict[str, Any]:
    """Read the server's messages (bounded) until a channel on ``topic`` is advertised."""
    deadline = time.monotonic() + timeout
    seen: list[str] = []
    while time.monotonic() < deadline:
        msg = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
        if isinstance(msg, str):
            doc = json.loads(msg)
            seen.append(doc.get("op", "?"))
            for ch in doc.get("channels", []) if doc.get("op") == "advertise" else []:
                if ch["topic"] == topic:
                    return ch
    raise AssertionError(f"{topic} not advertised within {timeout} s (ops seen: {seen})")


def _message(ws: Any, subscription: int, timeout: float) -> tuple[int, bytes]:
    """The first binary message-data frame (opcode 1) of ``subscription``: (log time ns, payload)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
        if isinstance(msg, bytes) and msg[0] == 1:
            sub, t_ns = struct.unpack_from("<IQ", msg, 1)
            if sub == subscription:
                return t_ns, msg[13:]
    raise AssertionError(f"no message on subscription {subscription} within {timeout} s")


def test_monitor_foxglove_serves_a_camera_image_to_a_websocket_client(hub: tuple[str, zenoh.Session]) -> None:
    from websockets.sync.client import connect

    ep, session = hub
    ns = "fox"
    keys = Keys(ns)
    port = free_port()
    rng = np.random.default_rng(3)
    front = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    wrist = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    stop = threading.Event()

    def publish() -> None:  # real observations on the sim's key, 20 Hz, while the client watches
        pub = session.declare_publisher(keys.sim_obs)
        for i in range(1200):  # ≤ 60 s
            if stop.is_set():
                break
            pub.put(Observation("e1", i, 0.1 * i, proprio=np.zeros(10, np.float32),
                                images={"front": front, "wrist": wrist}, task="sweep-trash",
                                condition="doritos").encode())
            time.sleep(0.05)
        pub.undeclare()

    mon = subprocess.Popen([*ABA, "monitor", "--foxglove", "--foxglove-port", str(port), "--connect", ep,
                            "--namespace", ns, "--max-seconds", "90"], stdout=subprocess.DEVNULL,
                           stderr=subprocess.PIPE, text=True, cwd=ROOT)
    feeder = threading.Thread(target=publish, daemon=True)
    try:
        line = _line(mon, "foxglove: serving")
        assert f"ws://127.0.0.1:{port}" in line
        feeder.start()
        with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], open_timeout=20,
                     close_timeout=2, max_size=None) as ws:
            assert ws.subprotocol == "foxglove.sdk.v1"
            channel = _advertised(ws, f"/{ns}/sim/obs/front/image", timeout=30)
            assert channel["schemaName"] == "foxglove.CompressedImage" and channel["encoding"] == "json"
            assert json.loads(channel["schema"])["title"] == "foxglove.CompressedImage"
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": channel["id"]}]}))
            t_ns, payload = _message(ws, 7, timeout=30)
        image = json.loads(payload)
        assert image["format"] == "png" and image["frame_id"] == "front"
        assert image["timestamp"]["sec"] * 10**9 + image["timestamp"]["nsec"] == t_ns
        png = base64.b64decode(image["data"])
        assert png[:8] == b"\x89PNG\r\n\x1a\n"
        decoded = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
        assert np.array_equal(decoded[:, :, ::-1], front)  # PNG is lossless: the very pixels published
        os.kill(mon.pid, signal.SIGINT)
        _out, err = mon.communicate(timeout=30)
        assert mon.returncode == 0, err[-2000:]
    finally:
        stop.set()
        if feeder.is_alive():
            feeder.join(10)
        _stop(mon)


def test_episode_recording_keeps_failures_and_deletes_successes(hub: tuple[str, zenoh.Session],
                                                                tmp_path: Path) -> None:
    from aba.tools.episode_recording import EpisodeRecording

    _ep, session = hub
    keys = Keys("evalrec")
    kept = []
    for seed, success in ((1, True), (2, False)):
        key = f"sweep-trash/paper/vanilla/{seed}"
        with EpisodeRecording(session, keys, "failures", tmp_path, key) as recording:
            assert _burst(session, keys, 20) == 20
            kept.append(recording.finish(success))
    assert kept == [None, "recordings/sweep-trash-paper-vanilla-2.mcap"]
    assert sorted(p.name for p in (tmp_path / "recordings").iterdir()) == ["sweep-trash-paper-vanilla-2.mcap"]
    rec = load_recording(tmp_path / kept[1])
    assert rec.indexed and sum(c.count for c in rec.raw_channels) == 20  # every sample, the last ones included
    with EpisodeRecording(session, keys, None, tmp_path, "x/y/z/3") as off:
        assert off.finish(False) is None and off.path is None
