"""Reading a recording of ``aba record`` back: :func:`load_recording` validates a whole file and
sums up its channels, :func:`iter_raw` yields its raw messages for replay.

:func:`load_recording` reads the file once, validating it (magic at both ends, every chunk's
CRC, the data section's CRC, the summary's CRC and that its statistics agree with the data), and
raises :class:`aba.tools.recording.RecordingError` naming the file and the problem: not an MCAP
file, truncated (no footer: the recorder was killed), corrupt (at which byte), or foreign (no raw
ABA channels). A module of its own beside the format (:mod:`aba.tools.recording`) and the writer
(:mod:`aba.tools.recording_writer`): ``aba replay``, ``--inspect`` and the tests read files
without writing any.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from aba.tools.recording import KIND, MAGIC, META_START, RAW, ZENOH_KEY, RecordingError

_FOOTER_OPCODE = 0x02
_FOOTER_RECORD = 1 + 8 + 20  # opcode, length, summary_start, summary_offset_start, summary_crc


@dataclass
class ChannelInfo:
    """One channel of a recording: its topic, kind (raw/decoded), encoding, schema and traffic."""

    id: int
    topic: str
    kind: str
    encoding: str
    schema: str
    key: str = ""
    count: int = 0
    bytes: int = 0
    first_ns: int = 0
    last_ns: int = 0


@dataclass
class Recording:
    """What :func:`load_recording` found in a valid file."""

    path: Path
    size: int
    library: str
    indexed: bool
    channels: dict[int, ChannelInfo] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    messages: int = 0
    start_ns: int = 0
    end_ns: int = 0

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9 if self.messages else 0.0

    @property
    def raw_channels(self) -> list[ChannelInfo]:
        return [c for c in self.channels.values() if c.kind == RAW]

    @property
    def namespace(self) -> str:
        return self.metadata.get(META_START, {}).get("namespace", "")

    def to_json(self) -> dict[str, Any]:
        return {
            "file": str(self.path), "bytes": self.size, "library": self.library, "indexed": self.indexed,
            "messages": self.messages, "duration_s": round(self.duration_s, 6), "start_ns": self.start_ns,
            "end_ns": self.end_ns, "metadata": self.metadata,
            "channels": [{"topic": c.topic, "kind": c.kind, "encoding": c.encoding, "schema": c.schema,
                          "key": c.key, "messages": c.count, "bytes": c.bytes,
                          "duration_s": round((c.last_ns - c.first_ns) / 1e9, 6) if c.count else 0.0}
                         for c in sorted(self.channels.values(), key=lambda c: (c.kind != RAW, c.topic))],
        }


class _Tracked:
    """A binary file that remembers how far it has been read (for naming where corruption starts)."""

    def __init__(self, f: Any) -> None:
        self.f, self.pos = f, 0

    def read(self, n: int = -1) -> bytes:
        data = self.f.read(n)
        self.pos += len(data)
        return data

    def readable(self) -> bool:
        return True


def _check_ends(path: Path) -> tuple[int, bytes]:
    if not path.exists():
        raise RecordingError(f"{path}: no such file")
    if not path.is_file():
        raise RecordingError(f"{path}: not a file")
    size = path.stat().st_size
    with path.open("rb") as f:
        head = f.read(len(MAGIC))
        if head != MAGIC:
            what = "it is empty" if size == 0 else f"it starts with {head[:8]!r}, not the MCAP magic {MAGIC!r}"
            raise RecordingError(f"{path}: not an MCAP file ({what})")
        if size < 2 * len(MAGIC) + _FOOTER_RECORD:
            raise RecordingError(f"{path}: truncated: {size} bytes, too short to hold an MCAP footer")
        f.seek(size - len(MAGIC) - _FOOTER_RECORD)
        tail = f.read()
    if tail[-len(MAGIC):] != MAGIC or tail[0] != _FOOTER_OPCODE:
        raise RecordingError(f"{path}: truncated: it does not end with an MCAP footer and magic (the recorder "
                             f"did not close it: killed, or the disk filled); its complete chunks can be salvaged "
                             f"with `mcap recover`")
    return size, tail


def _check_summary(path: Path, size: int, tail: bytes) -> tuple[int, int]:
    """The footer's summary CRC over the summary section; (summary_start, footer offset)."""
    summary_start, summary_offset_start, summary_crc = struct.unpack("<QQI", tail[9:29])
    footer_at = size - len(MAGIC) - _FOOTER_RECORD
    if summary_start and not (len(MAGIC) < summary_start <= footer_at):
        raise RecordingError(f"{path}: corrupt: the footer's summary offset {summary_start} lies outside the file")
    if summary_start and summary_crc:
        with path.open("rb") as f:
            f.seek(summary_start)
            data = f.read(footer_at - summary_start)
        crc = zlib.crc32(struct.pack("<BQQQ", _FOOTER_OPCODE, 20, summary_start, summary_offset_start),
                         zlib.crc32(data))
        if crc != summary_crc:
            raise RecordingError(f"{path}: corrupt: summary section CRC {crc:#010x} != {summary_crc:#010x} in the footer")
    return summary_start, footer_at


def _records(path: Path, on_record: Any) -> None:
    from mcap.stream_reader import StreamReader

    with path.open("rb") as f:
        tracked = _Tracked(f)
        try:
            for record in StreamReader(tracked, validate_crcs=True).records:  # type: ignore[arg-type]
                on_record(record)
        except RecordingError:
            raise
        except Exception as exc:  # the mcap library raises McapError, CRCValidationError, struct.error, zstd errors…
            reason = str(exc) or type(exc).__name__
            raise RecordingError(f"{path}: corrupt near byte {tracked.pos}: {type(exc).__name__}: {reason}") from None


def load_recording(path: Path | str, foreign_ok: bool = False) -> Recording:
    """Read and validate a whole recording (see the module docstring); ``foreign_ok``: accept an
    MCAP file without raw ABA channels."""
    from mcap.records import Channel, Header, Metadata, Schema, Statistics
    from mcap.records import Message as McapMessage

    path = Path(path)
    size, tail = _check_ends(path)
    summary_start, _ = _check_summary(path, size, tail)
    rec = Recording(path=path, size=size, library="", indexed=bool(summary_start))
    schemas: dict[int, str] = {}
    stats: list[Statistics] = []

    def on_record(r: Any) -> None:
        if isinstance(r, Header):
            rec.library = r.library
        elif isinstance(r, Schema):
            schemas[r.id] = r.name
        elif isinstance(r, Channel):
            if r.id not in rec.channels:
                meta = dict(r.metadata)
                rec.channels[r.id] = ChannelInfo(r.id, r.topic, meta.get(KIND, ""), r.message_encoding,
                                                 schemas.get(r.schema_id, ""), meta.get(ZENOH_KEY, ""))
        elif isinstance(r, McapMessage):
            ch = rec.channels.get(r.channel_id)
            if ch is None:
                raise RecordingError(f"{path}: corrupt: a message on channel {r.channel_id}, which no channel record "
                                     f"declares")
            if not ch.count:
                ch.first_ns = r.log_time
            ch.count += 1
            ch.bytes += len(r.data)
            ch.last_ns = max(ch.last_ns, r.log_time)
            rec.start_ns = r.log_time if not rec.messages else min(rec.start_ns, r.log_time)
            rec.end_ns = max(rec.end_ns, r.log_time)
            rec.messages += 1
        elif isinstance(r, Metadata):
            rec.metadata[r.name] = dict(r.metadata)
        elif isinstance(r, Statistics):
            stats.append(r)

    _records(path, on_record)
    if stats and stats[-1].message_count != rec.messages:
        raise RecordingError(f"{path}: corrupt: its index counts {stats[-1].message_count} messages, its data "
                             f"section holds {rec.messages}")
    if not foreign_ok and not rec.raw_channels:
        topics = ", ".join(sorted({c.topic for c in rec.channels.values()})[:8]) or "none"
        raise RecordingError(f"{path}: not a recording of `aba record`: no raw ABA channels (channel metadata "
                             f"{KIND}={RAW}); its channels: {topics}")
    return rec


def iter_raw(path: Path | str) -> Iterator[tuple[int, str, bytes]]:
    """(log_time ns, key, payload) of every raw message, in the order they were received (file
    order: per key, the order of arrival). Validate the file with :func:`load_recording` first."""
    from mcap.records import Channel
    from mcap.records import Message as McapMessage
    from mcap.stream_reader import StreamReader

    path = Path(path)
    raw: dict[int, str] = {}
    with path.open("rb") as f:
        for r in StreamReader(f, validate_crcs=True).records:
            if isinstance(r, Channel) and dict(r.metadata).get(KIND) == RAW:
                raw[r.id] = dict(r.metadata).get(ZENOH_KEY) or r.topic
            elif isinstance(r, McapMessage) and r.channel_id in raw:
                yield r.log_time, raw[r.channel_id], r.data
