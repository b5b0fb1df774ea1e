"""The decoded side of a recording: the Foxglove JSON schemas and the decoders that fill them.

``aba record`` writes these decoded channels next to the raw ones (:mod:`aba.tools.recording`
names the channels and their metadata) and ``aba monitor --foxglove`` serves the same ones live
(:mod:`aba.tools.foxglove_live`); both go through :class:`FoxgloveDecoder`, so a file and the live
view show the same topics in the same schemas:

* each camera as ``foxglove.CompressedImage`` (PNG; ``/<ns>/sim/obs/<camera>/image``), the
  segmentation as a colour-coded PNG (``…/<camera>/segmentation``);
* the proprioception (``/<ns>/sim/proprio``: pos m, rot6d, gripper_width m), the action chunks
  (``/<ns>/sim/action``: the first target and all T × 10 rows), the OOD verdicts
  (``/<ns>/detector/verdict``: score, threshold λ), the episode summaries with their sub-goals as
  0/1 (``/<ns>/sim/episode``) — plottable JSON;
* the expert's questions and answers as ``foxglove.Log`` (``/<ns>/expert/log``).

Kept apart from the file format and its reader: this is the only part that needs OpenCV and
knows the message classes' fields, and the live view needs it without the MCAP side.
"""

from __future__ import annotations

import base64
import json
from collections import Counter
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
