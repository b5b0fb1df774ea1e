"""The recording format of ``aba record``: an MCAP file, its channels, and their metadata.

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
  (``/<ns>/expert/log``). Their schemas and decoders: :mod:`aba.tools.foxglove_schemas`.

File metadata: ``aba.recording`` (namespace, key pattern, endpoint, version, start time) at the
start and ``aba.recording.end`` (counts) before the summary.

The writer is :mod:`aba.tools.recording_writer`, the validating reader
:mod:`aba.tools.recording_reader` (:func:`~aba.tools.recording_reader.load_recording` raises
:class:`RecordingError` naming the file and the problem: not an MCAP file, truncated, corrupt, or
foreign). This module holds only what both sides share, so neither imports the other.
"""

from __future__ import annotations

MAGIC = b"\x89MCAP0\r\n"
RAW = "raw"
DECODED = "decoded"
KIND = "aba.kind"
ZENOH_KEY = "zenoh.key"
META_START = "aba.recording"
META_END = "aba.recording.end"


class RecordingError(Exception):
    """A recording that cannot be read: the message names the file and the problem."""
