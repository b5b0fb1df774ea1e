"""Refused messages, counted by reason and logged once per (key, reason), within fixed bounds."""

from __future__ import annotations

import logging
import threading
from collections import Counter


class RejectLog:
    """Counts refused messages per reason; logs each distinct (key, reason) once.

    Bounded whatever senders do: a reason is cut to ``reason_chars`` characters, at most
    ``max_reasons`` distinct reasons are counted by name (the rest under :data:`OTHER_REASONS`,
    so the status reply stays small), and at most ``max_logged`` distinct ones are logged (then
    one line says the rest are only counted)."""

    OTHER_REASONS = "other (distinct reasons beyond those counted by name)"

    def __init__(self, logger: logging.Logger, max_reasons: int = 100, max_logged: int = 200,
                 reason_chars: int = 200) -> None:
        self._log = logger
        self._seen: set[tuple[str, str]] = set()
        self.counts: Counter[str] = Counter()
        self._lock = threading.Lock()
        self.max_reasons, self.max_logged, self.reason_chars = max_reasons, max_logged, reason_chars
        self._quiet = False

    def reject(self, key: str, reason: str) -> None:
        reason = reason[: self.reason_chars]
        with self._lock:
            named = reason in self.counts or len(self.counts) < self.max_reasons
            self.counts[reason if named else self.OTHER_REASONS] += 1
            first = (key, reason) not in self._seen and len(self._seen) < self.max_logged
            if first:
                self._seen.add((key, reason))
            silence = not first and not self._quiet and len(self._seen) >= self.max_logged
            self._quiet = self._quiet or silence
        if first:
            self._log.warning("rejected message on %s: %s (further identical rejections are only counted)", key, reason)
        elif silence:
            self._log.warning("%d distinct rejection reasons logged; from now on rejections are only counted "
                              "(the status reply's `rejected`)", self.max_logged)
