"""One rollout's recording inside the process that runs the episode (``aba lab eval --record
failures|all``): :class:`EpisodeRecording`, a :class:`aba.tools.recorder.Recorder` on the
process's own session, run on a background thread from before the episode to after it, the file
deleted after a success when only failures are kept. Apart from the live recorder, which it only
drives: ``aba record`` never needs it.
"""

from __future__ import annotations

import logging
import re
import threading
import time
from pathlib import Path
from typing import Any

from aba.tools.recorder import Recorder, RecordResult
from aba_runtime import __version__

RECORD_MODES = ("failures", "all")
log = logging.getLogger(__name__)


class EpisodeRecording:
    """One rollout's MCAP recording, in the process that runs it, as a context manager::

        with EpisodeRecording(session, keys, "failures", out, job.key) as recording:
            rec = run_the_episode()
            kept = recording.finish(rec.success)  # <out>/recordings/<task>-<condition>-<method>-<seed>.mcap, or None

    ``mode`` None records nothing (``finish`` gives None); ``"all"`` keeps every file,
    ``"failures"`` deletes a successful rollout's. The recorder subscribes to ``aba/<ns>/**`` of the
    process's own session (an eval worker's system has a namespace of its own, so the file holds
    that rollout alone) and writes on a background thread; ``finish`` waits until the samples have
    been quiet for ``settle_s`` (at most ``settle_max_s``), so the episode's last messages are in,
    and closes the file indexed. An exception in the ``with`` body closes it too, and keeps it. A
    write error (full disk) is logged and the rollout goes on: the file stays, valid up to its last
    complete chunk."""

    def __init__(self, session: Any, keys: Any, mode: str | None, out: Path | str, key: str,
                 metadata: dict[str, str] | None = None, image_hz: float = 10.0, settle_s: float = 0.1,
                 settle_max_s: float = 0.5) -> None:
        if mode is not None and mode not in RECORD_MODES:
            raise ValueError(f"record mode must be one of {', '.join(RECORD_MODES)}, got {mode!r}")
        self.mode, self.out = mode, Path(out)
        self.path = self.out / "recordings" / recording_name(key) if mode else None
        self._args = (session, keys, {"namespace": keys.namespace, "rollout": key, "aba_version": __version__,
                                      **(metadata or {})}, image_hz)
        self.settle_s, self.settle_max_s = settle_s, settle_max_s
        self._recorder: Recorder | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.result: RecordResult | None = None

    def __enter__(self) -> EpisodeRecording:
        if self.path is not None:
            session, keys, meta, image_hz = self._args
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._recorder = rec = Recorder(session, f"{keys.root}/**", self.path, metadata=meta, image_hz=image_hz)
            self._thread = threading.Thread(target=self._run, args=(rec,), name="episode-recorder", daemon=True)
            self._thread.start()
        return self

    def _run(self, rec: Recorder) -> None:
        self.result = rec.run(self._stop.is_set)

    def _close(self) -> RecordResult | None:
        if self._thread is None or self._recorder is None:
            return self.result
        deadline = time.monotonic() + self.settle_max_s
        while time.monotonic() < deadline and time.monotonic() - self._recorder.last_sample < self.settle_s:
            time.sleep(0.02)
        self._stop.set()
        self._thread.join(60)
        self._thread = None
        if self.result is not None and self.result.error:
            log.warning("recording %s: %s", self.path, self.result.error)
        return self.result

    def finish(self, success: bool) -> str | None:
        """Close the file; the path kept (relative to ``out``), or None (not recording, or a success
        with ``failures``)."""
        if self.path is None:
            return None
        self._close()
        if self.mode == "failures" and success:
            self.path.unlink(missing_ok=True)
            return None
        return str(self.path.relative_to(self.out))

    def __exit__(self, *exc: object) -> None:
        self._close()


def recording_name(key: str) -> str:
    """``sweep-trash/doritos/aba/1000`` → ``sweep-trash-doritos-aba-1000.mcap`` (a safe file name)."""
    return re.sub(r"[^\w.+-]+", "_", key.replace("/", "-")) + ".mcap"
