"""The recording format of ``aba record``: an MCAP file, its channels, and the reader.

Channels:

* **raw** — one per Zenoh key, topic = the key (``aba/sim0/sim/obs``), ``message_encoding``
  ``msgpack``, no schema (msgpack is self-describing), channel metadata ``aba.kind = raw`` and
  ``zenoh.key``. A message's data is the exact payload received; ``log_time`` = receive time (ns
  since the Unix epoch, monotonic within one recording), ``sequence`` = its index on that key.
  Replay uses only these.
* **decoded** — for Foxglove Studio, ``aba.kind = decoded``, JSON-encoded, under ``/<ns>/...``:
  each camera as ``foxglove.CompressedImage`` (PNG; ``/<ns>/sim/obs/<camera>/image``; at most
  ``aba record --image-hz`` per camera, default 10 Hz, the control rate), the
  segmentation as a colour-coded PNG (``…/<camera>/segmentation``), the proprioception
  (``/<ns>/sim/proprio``: pos m, rot6d, gripper_width m), the action chunks
  (``/<ns>/sim/action``: the first target and all T × 10 rows), the OOD verdicts
  (``/<ns>/detector/verdict``: score, threshold λ), the episode summaries with their sub-goals as
  0/1 (``/<ns>/sim/episode``), and the expert's questions and answers as ``foxglove.Log``
  (``/<ns>/expert/log``).

File metadata: ``aba.recording`` (namespace, key pattern, endpoint, version, start time) at the
start and ``aba.recording.end`` (counts) before the summary.

:func:`load_recording` reads a whole file once, validating it (magic at both ends, every chunk's
CRC, the data section's CRC, the summary's CRC and that its statistics agree with the data), and
raises :class:`RecordingError` naming the file and the problem: not an MCAP file, truncated (no
footer: the recorder was killed), corrupt (at which byte), or foreign (no raw ABA channels).
"""

from __future__ import annotations

import base64
import json
import struct
import zlib
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from aba_proto import (
    ActionChunk,
    EpisodeSummary,
    FeedbackReply,
    FeedbackRequest,
    Message,
    Observation,
    OODVerdict,
    ProtocolError,
    decode,
)
from aba_proto.spaces import ACTION_FIELDS, PROPRIO_FIELDS

MAGIC = b"\x89MCAP0\r\n"
RAW = "raw"
DECODED = "decoded"
KIND = "aba.kind"
ZENOH_KEY = "zenoh.key"
META_START = "aba.recording"
META_END = "aba.recording.end"
_FOOTER_OPCODE = 0x02
_FOOTER_RECORD = 1 + 8 + 20  # opcode, length, summary_start, summary_offset_start, summary_crc


class RecordingError(Exception):
    """A recording that cannot be read: the message names the file and the problem."""


# ---------------------------------------------------------------- Foxglove schemas (JSON schema)

_TIME = {"type": "object", "title": "time", "properties": {
    "sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}}
COMPRESSED_IMAGE = {
    "title": "foxglove.CompressedImage", "description": "A compressed image", "type": "object",
    "properties": {"timestamp": _TIME, "frame_id": {"type": "string"},
                   "data": {"type": "string", "contentEncoding": "base64"}, "format": {"type": "string"}}}
LOG = {
    "title": "foxglove.Log", "description": "A log message", "type": "object",
    "properties": {"timestamp": _TIME,
                   "level": {"title": "foxglove.LogLevel", "oneOf": [
                       {"title": t, "const": i} for i, t in enumerate(("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR",
                                                                       "FATAL"))]},
                   "message": {"type": "string"}, "name": {"type": "string"}, "file": {"type": "string"},
                   "line": {"type": "integer", "minimum": 0}}}


def _plain(title: str, props: dict[str, str]) -> dict[str, Any]:
    types = {"s": {"type": "string"}, "i": {"type": "integer"}, "n": {"type": "number"}, "b": {"type": "boolean"},
             "v": {"type": "array", "items": {"type": "number"}}, "o": {"type": "object"},
             "m": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}}}
    return {"title": title, "type": "object", "properties": {k: types[t] for k, t in props.items()}}


SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.CompressedImage": COMPRESSED_IMAGE,
    "foxglove.Log": LOG,
    "aba.Proprio": _plain("aba.Proprio", {"episode_id": "s", "step": "i", "sim_time": "n", "pos": "v", "rot6d": "v",
                                          "gripper_width": "n", "done": "b"}),
    "aba.ActionChunk": _plain("aba.ActionChunk", {"episode_id": "s", "start_step": "i", "n_execute": "i", "source": "s",
                                                  "pos": "v", "rot6d": "v", "gripper": "n", "actions": "m"}),
    "aba.OODVerdict": _plain("aba.OODVerdict", {"episode_id": "s", "step": "i", "score": "n", "threshold": "n",
                                                "is_ood": "b", "margin": "n"}),
    "aba.EpisodeSummary": _plain("aba.EpisodeSummary", {"episode_id": "s", "task": "s", "condition": "s", "seed": "i",
                                                        "steps": "i", "success": "i", "subgoals": "o", "reason": "s"}),
}


def _stamp(t_ns: int) -> dict[str, int]:
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


_PALETTE = np.random.default_rng(7).integers(40, 256, (256, 3), dtype=np.uint8)
_PALETTE[0] = 0  # label 0 (background / table) black
_PALETTE_BGR = np.ascontiguousarray(_PALETTE[:, ::-1]).reshape(256, 1, 3)  # a cv2.LUT table


def png(image: np.ndarray, bgr: bool = False) -> bytes:
    """(H, W, 3) uint8 RGB (or BGR with ``bgr``) or (H, W) uint8 → PNG bytes."""
    import cv2

    if image.ndim == 3 and not bgr:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)  # OpenCV writes BGR
    ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def warm_up() -> None:
    """Import and run the image encoder once (OpenCV's import and first PNG cost ~0.1–0.3 s of CPU):
    a recorder calls this before it starts, not on the system's first camera frame."""
    segmentation_png(np.zeros((2, 2), np.uint8))
    png(np.zeros((2, 2, 3), np.uint8))


def colour_labels(seg: np.ndarray) -> np.ndarray:
    """(H, W) uint8 label ids → (H, W, 3) uint8 RGB, one fixed colour per id (0 black)."""
    return _PALETTE[seg]


def segmentation_png(seg: np.ndarray) -> bytes:
    """(H, W) uint8 label ids → PNG of :func:`colour_labels` (through a lookup table, no copy per pixel in Python)."""
    import cv2

    return png(cv2.LUT(cv2.merge([seg, seg, seg]), _PALETTE_BGR), bgr=True)


def decoded_topic(key: str, suffix: str = "") -> str:
    """``aba/sim0/sim/obs`` → ``/sim0/sim/obs`` (+ ``/suffix``): decoded topics never collide with keys."""
    rest = key.split("/", 1)[1] if key.startswith("aba/") else key
    return "/" + rest + (f"/{suffix}" if suffix else "")


def _vec(a: np.ndarray) -> list[float]:
    return [round(float(x), 6) for x in np.asarray(a, np.float64).reshape(-1)]


def decode_for_foxglove(key: str, msg: Message, t_ns: int, images: bool = True) -> list[tuple[str, str, bytes]]:
    """The decoded messages of one received message: (topic, schema name, JSON bytes) each.
    Message classes without a decoded form give none; ``images`` False leaves an observation's
    images out (its proprioception stays)."""
    out: list[tuple[str, str, dict[str, Any]]] = []
    if isinstance(msg, Observation):
        for cam, img in (msg.images if images else {}).items():
            out.append((decoded_topic(key, f"{cam}/image"), "foxglove.CompressedImage",
                        {"timestamp": _stamp(t_ns), "frame_id": cam, "format": "png",
                         "data": base64.b64encode(png(img)).decode()}))
        for cam, seg in ((msg.segmentation or {}) if images else {}).items():
            out.append((decoded_topic(key, f"{cam}/segmentation"), "foxglove.CompressedImage",
                        {"timestamp": _stamp(t_ns), "frame_id": cam, "format": "png",
                         "data": base64.b64encode(segmentation_png(seg)).decode()}))
        p = msg.proprio
        out.append((decoded_topic(key.rsplit("/", 1)[0], "proprio"), "aba.Proprio",
                    {"episode_id": msg.episode_id, "step": msg.step, "sim_time": float(msg.sim_time),
                     "pos": _vec(p[PROPRIO_FIELDS["pos"]]), "rot6d": _vec(p[PROPRIO_FIELDS["rot6d"]]),
                     "gripper_width": float(p[PROPRIO_FIELDS["gripper_width"]][0]), "done": bool(msg.done)}))
    elif isinstance(msg, ActionChunk):
        first = msg.actions[0] if len(msg.actions) else np.zeros(10, np.float32)
        out.append((decoded_topic(key), "aba.ActionChunk",
                    {"episode_id": msg.episode_id, "start_step": msg.start_step, "n_execute": msg.n_execute,
                     "source": msg.source, "pos": _vec(first[ACTION_FIELDS["pos"]]),
                     "rot6d": _vec(first[ACTION_FIELDS["rot6d"]]), "gripper": float(first[ACTION_FIELDS["gripper"]][0]),
                     "actions": [_vec(row) for row in msg.actions]}))
    elif isinstance(msg, OODVerdict):
        out.append((decoded_topic(key), "aba.OODVerdict",
                    {"episode_id": msg.episode_id, "step": msg.step, "score": float(msg.score),
                     "threshold": float(msg.threshold), "is_ood": bool(msg.is_ood),
                     "margin": float(msg.score) - float(msg.threshold)}))
    elif isinstance(msg, EpisodeSummary):
        out.append((decoded_topic(key), "aba.EpisodeSummary",
                    {"episode_id": msg.episode_id, "task": msg.task, "condition": msg.condition, "seed": msg.seed,
                     "steps": msg.steps, "success": int(msg.success),
                     "subgoals": {k: int(v) for k, v in msg.subgoals.items()}, "reason": msg.reason}))
    elif isinstance(msg, FeedbackRequest | FeedbackReply):
        if isinstance(msg, FeedbackRequest):
            text = (f"question {msg.request_id} (episode {msg.episode_id}, step {msg.step}, {msg.reason}): "
                    f"labels {', '.join(msg.labels) or '-'}; in force: {msg.description or '-'}"
                    + (f"; parse error: {msg.error}" if msg.error else ""))
        else:
            text = (f"answer {msg.request_id} from {msg.expert or 'expert'}: {msg.text}"
                    + (" (timed out)" if msg.timed_out else "") + f" after {msg.latency_s:.2f} s")
        out.append((decoded_topic(key), "foxglove.Log",
                    {"timestamp": _stamp(t_ns), "level": 2, "message": text, "name": "expert", "file": "", "line": 0}))
    return [(topic, schema, json.dumps(body, separators=(",", ":")).encode()) for topic, schema, body in out]


class FoxgloveDecoder:
    """Received payloads → their decoded Foxglove messages (:func:`decode_for_foxglove`), with the
    camera-image rate limit: the one decoding path of ``aba record`` (the decoded channels of the
    file) and ``aba monitor --foxglove`` (the live WebSocket channels).

    ``image_hz`` > 0: an observation key's images at most that often (its proprioception every
    time). A payload that is not a message counts in ``undecodable``, a message whose decoded form
    fails (odd shapes) in ``errors``; neither raises."""

    def __init__(self, image_hz: float = 0.0) -> None:
        self._image_gap_ns = int(1e9 / image_hz) if image_hz > 0 else 0
        self._next_image: dict[str, int] = {}
        self.undecodable: Counter[str] = Counter()
        self.errors: Counter[str] = Counter()

    def __call__(self, key: str, payload: bytes, t_ns: int, images: bool = True) -> list[tuple[str, str, bytes]]:
        """(topic, schema name, JSON bytes) of each decoded message; ``images`` False: no images this time."""
        try:
            msg = decode(payload)
        except ProtocolError:
            self.undecodable[key] += 1
            return []
        images = images and t_ns >= self._next_image.get(key, 0)
        if images and self._image_gap_ns and isinstance(msg, Observation):
            self._next_image[key] = t_ns + self._image_gap_ns
        try:
            return decode_for_foxglove(key, msg, t_ns, images=images)
        except Exception:  # a decoded form that fails must not stop the recording or the live view
            self.errors[key] += 1
            return []


# ---------------------------------------------------------------- reading and validating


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
