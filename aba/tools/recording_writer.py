"""The file side of ``aba record``, no Zenoh: :class:`RecordingWriter` writes received payloads into
an MCAP file in the format of :mod:`aba.tools.recording`.

``add(key, payload, log_time_ns)`` writes the raw message and its decoded Foxglove messages;
``close()`` writes the summary (indexed file). Chunks are zstd-compressed, at most ``chunk_bytes``
(1 MiB) of messages, and go to the file as they are completed (``os.write`` on an unbuffered
descriptor; :meth:`RecordingWriter.flush` ends the chunk in progress, which the recorder does every
``flush_s``): a crash loses at most the chunk in progress. A write error (full disk, file size
limit) truncates the file back to the end of its last complete chunk, appends the data-end record,
a footer without summary and the magic — a valid, unindexed MCAP file up to that point — and
raises :class:`RecordWriteError`.

With ``background`` (as :class:`aba.tools.recorder.Recorder` uses it) the decoded forms —
msgpack decoding, PNG encoding, JSON: most of the recorder's CPU — are made on a thread of their
own, at a lower priority (``decode_nice``, Linux per-thread nice), fed by a bounded queue
(``decode_queue`` payloads); when it falls behind, the decoded forms of the newest payloads are
dropped and counted (``decoded_dropped``) — never a raw message. Their results are written by the
writing thread (:meth:`RecordingWriter.pump`, and at close).

A payload that does not decode as a message is still recorded raw, and counted
(``undecodable``); decoded channels are made by :class:`aba.tools.foxglove_schemas.FoxgloveDecoder`
(the decoding ``aba monitor --foxglove`` serves live) for the message classes listed in
:func:`aba.tools.foxglove_schemas.decode_for_foxglove`. Apart from the live recorder so that the
file side can be driven, and tested, without a Zenoh session.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import threading
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from aba.tools.foxglove_schemas import SCHEMAS, FoxgloveDecoder
from aba.tools.recording import DECODED, KIND, MAGIC, META_END, META_START, RAW, ZENOH_KEY
from aba_runtime import __version__


class RecordWriteError(RuntimeError):
    """Writing the recording failed; the file was closed valid up to its last complete chunk."""


class _Sink:
    """The MCAP writer's output: an unbuffered file descriptor that counts the bytes written."""

    def __init__(self, path: Path, fail_after: int | None = None) -> None:
        self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self.pos = 0
        self.fail_after = fail_after  # tests: raise ENOSPC past this many bytes

    def write(self, data: bytes | bytearray | memoryview) -> int:
        view = memoryview(data)
        total = len(view)
        while view:
            if self.fail_after is not None and self.pos + len(view) > self.fail_after:
                raise OSError(28, "No space left on device (simulated)")
            n = os.write(self.fd, view)
            self.pos += n
            view = view[n:]
        return total

    def tell(self) -> int:
        return self.pos

    def flush(self) -> None:
        pass

    def close(self) -> None:
        os.close(self.fd)


@dataclass
class RecordStats:
    """Counts of one recording."""

    messages: int = 0
    payload_bytes: int = 0
    decoded: int = 0
    undecodable: Counter[str] = field(default_factory=Counter)  # key → payloads that are not messages
    decode_errors: Counter[str] = field(default_factory=Counter)  # key → messages whose decoded form failed
    dropped: int = 0  # samples dropped because the write queue was full
    decoded_dropped: int = 0  # payloads recorded raw only: the background decoding was behind
    keys: Counter[str] = field(default_factory=Counter)

    def to_json(self) -> dict[str, Any]:
        return {"messages": self.messages, "payload_bytes": self.payload_bytes, "decoded_messages": self.decoded,
                "undecodable": dict(self.undecodable), "decode_errors": dict(self.decode_errors),
                "dropped": self.dropped, "decoded_dropped": self.decoded_dropped, "keys": dict(self.keys)}


class RecordingWriter:
    """Writes a recording file; see the module docstring."""

    def __init__(self, path: Path | str, metadata: dict[str, str] | None = None, decoded: bool = True,
                 chunk_bytes: int = 1 << 20, fail_after: int | None = None, image_hz: float = 0.0,
                 background: bool = False, decode_queue: int = 32, decode_nice: int = 10) -> None:
        """``image_hz`` > 0: decoded camera images at most that often per key (the raw channel keeps
        every one); ``background``: decode on a thread of its own (see the module docstring)."""
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self.decoded = decoded
        self._decoder = FoxgloveDecoder(image_hz)
        self.stats = RecordStats(undecodable=self._decoder.undecodable, decode_errors=self._decoder.errors)
        self._sink = _Sink(self.path, fail_after)
        self._writer = Writer(self._sink, chunk_size=chunk_bytes, compression=CompressionType.ZSTD,  # type: ignore[arg-type]
                              enable_data_crcs=True)
        self._raw: dict[str, int] = {}
        self._seq: Counter[int] = Counter()
        self._decoded: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._closed = False
        self.error: str = ""
        self._safe = 0  # file offset after the last complete write (chunk boundary)
        self._todo: queue.Queue[tuple[str, bytes, int] | None] = queue.Queue(maxsize=max(1, decode_queue))
        self._done: queue.SimpleQueue[tuple[str, int, list[tuple[str, str, bytes]]]] = queue.SimpleQueue()
        self._bg: threading.Thread | None = None
        if decoded and background:
            self._bg = threading.Thread(target=self._decode_loop, args=(decode_nice,), name="recorder-decode",
                                        daemon=True)
            self._bg.start()
        self._guard(lambda: (self._writer.start(profile="", library=f"aba {__version__} (mcap-python)"),
                             self._writer.add_metadata(META_START, dict(metadata or {}))))

    @property
    def bytes_written(self) -> int:
        return self._sink.pos

    # -------------------------------------------------------------- error handling
    def _guard(self, action: Callable[[], object]) -> None:
        if self._closed:
            raise RecordWriteError(f"{self.path}: the recording is closed{': ' + self.error if self.error else ''}")
        try:
            action()
        except OSError as exc:
            self._salvage(exc)
        self._safe = self._sink.pos

    def _salvage(self, exc: OSError) -> None:
        """Cut the file back to its last complete chunk and close it as a valid, unindexed MCAP file."""
        from mcap.data_stream import RecordBuilder
        from mcap.records import DataEnd, Footer

        self._closed = True
        self._stop_decoding(wait=False)
        kept = self.stats.messages
        try:
            os.ftruncate(self._sink.fd, self._safe)
            os.lseek(self._sink.fd, self._safe, os.SEEK_SET)
            self._sink.pos, self._sink.fail_after = self._safe, None
            builder = RecordBuilder()
            DataEnd(0).write(builder)
            Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(builder)
            self._sink.write(builder.end())
            self._sink.write(MAGIC)
            closing = (f"the file is a valid MCAP file up to its last complete chunk ({self._safe} bytes, "
                       f"without an index)")
        except OSError as exc2:
            closing = f"closing it failed too ({exc2}); `mcap recover` can salvage its complete chunks"
        finally:
            self._sink.close()
        self.error = f"writing {self.path} failed after {kept} messages: {exc.strerror or exc}; {closing}"
        raise RecordWriteError(self.error) from None

    # -------------------------------------------------------------- writing
    def _schema(self, name: str) -> int:
        if name not in self._schemas:
            self._schemas[name] = self._writer.register_schema(name, "jsonschema",
                                                               json.dumps(SCHEMAS[name]).encode())
        return self._schemas[name]

    def _channel_raw(self, key: str) -> int:
        if key not in self._raw:
            self._raw[key] = self._writer.register_channel(key, "msgpack", 0, {KIND: RAW, ZENOH_KEY: key})
        return self._raw[key]

    def _channel_decoded(self, topic: str, schema: str, key: str) -> int:
        if topic not in self._decoded:
            self._decoded[topic] = self._writer.register_channel(topic, "json", self._schema(schema),
                                                                 {KIND: DECODED, "aba.source": key})
        return self._decoded[topic]

    def _add(self, channel: int, t_ns: int, data: bytes) -> None:
        self._writer.add_message(channel, log_time=t_ns, data=data, publish_time=t_ns, sequence=self._seq[channel])
        self._seq[channel] += 1

    def _write_decoded(self, key: str, t_ns: int, out: list[tuple[str, str, bytes]]) -> None:
        for topic, schema, data in out:
            self._add(self._channel_decoded(topic, schema, key), t_ns, data)
            self.stats.decoded += 1

    def _decode_loop(self, nice: int) -> None:
        """The background decoding thread: payloads in ``_todo`` → decoded forms in ``_done``."""
        if nice:
            with contextlib.suppress(AttributeError, OSError):  # Linux: a thread's own nice value
                os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
        while True:
            item = self._todo.get()
            if item is None or self._closed:
                return
            key, payload, t_ns = item
            self._done.put((key, t_ns, self._decoder(key, payload, t_ns)))

    def _stop_decoding(self, wait: bool) -> None:
        if self._bg is None:
            return
        if wait:
            self._todo.put(None)  # after what is queued: every accepted payload gets decoded
            self._bg.join(60)
        else:
            with contextlib.suppress(queue.Full):
                self._todo.put_nowait(None)
        self._bg = None

    def _drain(self) -> None:
        while True:
            try:
                key, t_ns, out = self._done.get_nowait()
            except queue.Empty:
                return
            self._write_decoded(key, t_ns, out)

    def add(self, key: str, payload: bytes, t_ns: int) -> None:
        """Record one received payload (raw, and decoded where it has a decoded form)."""

        def write() -> None:
            self._add(self._channel_raw(key), t_ns, payload)
            self.stats.messages += 1
            self.stats.payload_bytes += len(payload)
            self.stats.keys[key] += 1
            if not self.decoded:
                return
            if self._bg is None:
                self._write_decoded(key, t_ns, self._decoder(key, payload, t_ns))
                return
            try:
                self._todo.put_nowait((key, payload, t_ns))
            except queue.Full:
                self.stats.decoded_dropped += 1
            self._drain()

        self._guard(write)

    def pump(self) -> None:
        """Write the decoded forms the background thread has finished (``background`` only)."""
        if self._bg is not None:
            self._guard(self._drain)

    def flush(self) -> None:
        """Write the chunk in progress now (bounds what a crash can lose)."""
        self._guard(self._writer.flush)

    def close(self, extra: dict[str, Any] | None = None) -> None:
        """Write the end metadata and the summary (index, statistics) and close the file."""
        if self._closed:
            return
        if self._bg is not None:
            self._stop_decoding(wait=True)
            self._guard(self._drain)
        end = {k: json.dumps(v) if not isinstance(v, str) else v
               for k, v in {**self.stats.to_json(), **(extra or {})}.items()}
        self._guard(lambda: (self._writer.add_metadata(META_END, end), self._writer.finish()))
        self._closed = True
        self._sink.close()
