"""``aba monitor --foxglove``: the decoded channels, live, over the Foxglove WebSocket protocol.

A :class:`FoxgloveBridge` runs a ``foxglove-sdk`` WebSocket server (its own
:class:`foxglove.Context`, bound to 127.0.0.1 by default) and serves the same decoded channels
``aba record`` writes into its files — the cameras and the segmentation as
``foxglove.CompressedImage`` (PNG), the proprioception, action chunks, OOD verdicts and episode
summaries as plottable JSON, the expert's questions and answers as ``foxglove.Log`` — made by the
same :class:`aba.tools.foxglove_schemas.FoxgloveDecoder`, with the same JSON schemas
(:data:`aba.tools.foxglove_schemas.SCHEMAS`). Foxglove Studio (or the app) opens it with *Open
connection → Foxglove WebSocket → ws://127.0.0.1:8765*.

It takes no Zenoh declaration of its own: the monitor's one subscriber hands it every sample
(:meth:`FoxgloveBridge.offer`), which only queues the payload (at most ``queue_max`` waiting;
beyond that the live view drops, and counts, rather than hold up the Zenoh callback). A
background thread decodes and logs. A channel is advertised when its first message is decoded;
after that a key whose channels nobody subscribes to is not decoded again (bar a re-check every
``rescan_s`` for new topics), and an observation's images are PNG-encoded only while one of its
image channels has a subscriber — an idle server costs the monitor next to nothing.
"""

from __future__ import annotations

import contextlib
import json
import queue
import threading
import time
from typing import Any

from aba.tools.foxglove_schemas import SCHEMAS, FoxgloveDecoder
from aba.tools.recording import DECODED, KIND

DEFAULT_PORT = 8765


class FoxgloveBridge:
    """A Foxglove WebSocket server fed with received (key, payload) pairs; see the module docstring."""

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT, image_hz: float = 10.0,
                 queue_max: int = 64, rescan_s: float = 2.0, name: str = "aba monitor") -> None:
        import foxglove

        self._fg = foxglove
        self._context = foxglove.Context()
        self.server = foxglove.start_server(name=name, host=host, port=port, context=self._context)
        self.host = host
        self.decoder = FoxgloveDecoder(image_hz)
        self.rescan_s = rescan_s
        self._channels: dict[str, Any] = {}  # topic → foxglove.Channel
        self._by_key: dict[str, list[Any]] = {}  # key → the channels its messages gave
        self._images: dict[str, list[Any]] = {}  # key → its image channels
        self._checked: dict[str, float] = {}  # key → when it was last decoded
        self._queue: queue.Queue[tuple[str, bytes, int]] = queue.Queue(maxsize=queue_max)
        self.dropped = 0  # samples the live view had no room for
        self.published = 0  # decoded messages logged
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="foxglove-bridge", daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        """The port the server listens on (the one asked for, or the one chosen for port 0)."""
        return int(self.server.port)

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def offer(self, key: str, payload: bytes, t_ns: int | None = None) -> None:
        """Queue one received payload (never blocks: a full queue drops it, counted)."""
        try:
            self._queue.put_nowait((key, payload, time.time_ns() if t_ns is None else t_ns))
        except queue.Full:
            self.dropped += 1

    def _channel(self, topic: str, schema: str, key: str) -> Any:
        ch = self._channels.get(topic)
        if ch is None:
            fg = self._fg
            ch = self._channels[topic] = fg.Channel(
                topic, schema=fg.Schema(name=schema, encoding="jsonschema", data=json.dumps(SCHEMAS[schema]).encode()),
                message_encoding="json", context=self._context, metadata={KIND: DECODED, "aba.source": key})
            self._by_key.setdefault(key, []).append(ch)
            if schema == "foxglove.CompressedImage":
                self._images.setdefault(key, []).append(ch)
        return ch

    def publish(self, key: str, payload: bytes, t_ns: int) -> int:
        """Decode one payload and log its decoded messages (those anyone may want); how many were logged."""
        chans = self._by_key.get(key)
        now = time.monotonic()
        if (chans is not None and not any(c.has_sinks() for c in chans)
                and now - self._checked.get(key, 0.0) < self.rescan_s):
            return 0  # nobody watches this key's channels: not even decoded
        self._checked[key] = now
        images = self._images.get(key)
        want_images = not images or any(c.has_sinks() for c in images)
        n = 0
        for topic, schema, data in self.decoder(key, payload, t_ns, images=want_images):
            self._channel(topic, schema, key).log(data, log_time=t_ns)
            n += 1
        self.published += n
        return n

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                key, payload, t_ns = self._queue.get(timeout=0.2)
            except queue.Empty:
                continue
            self.publish(key, payload, t_ns)

    def stats(self) -> dict[str, Any]:
        """Counts for the monitor's snapshot."""
        return {"url": self.url, "channels": sorted(self._channels), "published": self.published,
                "dropped": self.dropped, "undecodable": dict(self.decoder.undecodable),
                "decode_errors": dict(self.decoder.errors)}

    def close(self) -> None:
        """Stop the thread and the server (clients are disconnected)."""
        self._stop.set()
        self._thread.join(5)
        for ch in self._channels.values():
            with contextlib.suppress(Exception):
                ch.close()
        self.server.stop()
