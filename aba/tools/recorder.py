"""``aba record``'s Zenoh side: :class:`Recorder` writes every message under a namespace into an
MCAP file (the file side: :class:`aba.tools.recording_writer.RecordingWriter`; the format:
:mod:`aba.tools.recording`).

One client session, one subscriber (no publisher, no query). The callback only timestamps the
payload and queues it (≤ ``queue_mb`` pending; beyond that samples are dropped and counted, so a
slow disk never blocks the system's routing); the calling thread writes, the decoded forms are
made in the background (the writer's ``background``). It stops on SIGINT/SIGTERM
(:class:`aba_runtime.signals.StopSignals`), after ``max_seconds``, or at ``max_mb``, and always
closes the file. Every sample Zenoh received before the stop is written: a Python callback runs on
a thread of its own, fed by a queue, so samples are still handed to it after ``undeclare()``
returns; the recorder writes on until the subscriber's handler is dropped (its last sample
delivered; bounded by ``drain_s``), then closes. One rollout's recording inside the process that
runs it is :class:`aba.tools.episode_recording.EpisodeRecording`.
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from aba.tools.foxglove_schemas import warm_up
from aba.tools.recording_writer import RecordingWriter, RecordStats, RecordWriteError


@dataclass
class RecordResult:
    """How a recording ended: ``reason`` ∈ signal, max-seconds, max-mb, write-error."""

    path: Path
    reason: str
    stats: RecordStats
    bytes: int
    seconds: float
    error: str = ""


class Recorder:
    """Subscribes to ``pattern`` on a session and writes what arrives; see the module docstring."""

    def __init__(self, session: Any, pattern: str, out: Path | str, metadata: dict[str, str] | None = None,
                 decoded: bool = True, max_mb: float | None = None, flush_s: float = 1.0, queue_mb: float = 256.0,
                 chunk_bytes: int = 1 << 20, fail_after: int | None = None, image_hz: float = 0.0,
                 background: bool = True, drain_s: float = 10.0) -> None:
        import zenoh

        self.session, self.pattern = session, pattern
        if decoded:
            warm_up()  # the encoder's import and first run, before the first sample rather than on it
        self.writer = RecordingWriter(out, metadata={**(metadata or {}), "pattern": pattern}, decoded=decoded,
                                      chunk_bytes=chunk_bytes, fail_after=fail_after, image_hz=image_hz,
                                      background=background)
        self.max_bytes = None if max_mb is None else int(max_mb * 1e6)
        self.flush_s = flush_s
        self._queue: queue.SimpleQueue[tuple[int, str, bytes]] = queue.SimpleQueue()
        self._pending = 0
        self._queue_limit = int(queue_mb * 1e6)
        self._lock = threading.Lock()
        self.dropped = 0
        # receive times: the wall clock at start, advanced by the monotonic clock (never goes back)
        self._wall0, self._mono0 = time.time_ns(), time.monotonic_ns()
        self.last_sample = time.monotonic()  # when the latest sample arrived
        self.drain_s = drain_s
        self._handler_dropped = threading.Event()  # the subscriber's callback has had its last sample
        self._sub = session.declare_subscriber(pattern, zenoh.handlers.Callback(self._on_sample,
                                                                                self._handler_dropped.set))

    def _on_sample(self, sample: Any) -> None:
        mono = time.monotonic_ns()
        self.last_sample = mono / 1e9
        t_ns = self._wall0 + (mono - self._mono0)
        payload = sample.payload.to_bytes()
        with self._lock:
            if self._pending + len(payload) > self._queue_limit:
                self.dropped += 1
                return
            self._pending += len(payload)
        self._queue.put((t_ns, str(sample.key_expr), payload))

    def _write_one(self, timeout: float) -> bool:
        try:
            t_ns, key, payload = self._queue.get(timeout=timeout)
        except queue.Empty:
            return False
        with self._lock:
            self._pending -= len(payload)
        self.writer.add(key, payload, t_ns)
        return True

    def run(self, stop: Callable[[], bool], max_seconds: float | None = None) -> RecordResult:
        """Record until ``stop()`` is true, ``max_seconds`` pass or ``max_mb`` is reached; close the file."""
        t0 = time.monotonic()
        last_flush = t0
        reason, error = "signal", ""
        try:
            while True:
                if stop():
                    break
                if max_seconds is not None and time.monotonic() - t0 >= max_seconds:
                    reason = "max-seconds"
                    break
                self._write_one(0.1)
                self.writer.pump()
                if self.max_bytes is not None and self.writer.bytes_written >= self.max_bytes:
                    reason = "max-mb"
                    break
                if time.monotonic() - last_flush >= self.flush_s:
                    self.writer.flush()
                    last_flush = time.monotonic()
            self._sub.undeclare()
            if reason != "max-mb":  # what had arrived before the subscriber went, to its last sample
                deadline = time.monotonic() + self.drain_s
                while not self._handler_dropped.is_set() and time.monotonic() < deadline:
                    self._write_one(0.05)
                while self._write_one(0.0):
                    pass
            self.writer.stats.dropped = self.dropped
            self.writer.close({"reason": reason, "seconds": round(time.monotonic() - t0, 3)})
        except RecordWriteError as exc:
            reason, error = "write-error", str(exc)
            with contextlib.suppress(Exception):  # already undeclared
                self._sub.undeclare()
        self.writer.stats.dropped = self.dropped
        return RecordResult(self.writer.path, reason, self.writer.stats, self.writer.bytes_written,
                            time.monotonic() - t0, error)
