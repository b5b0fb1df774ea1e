"""Rollout records as JSON lines: one object per finished rollout, appended as it finishes,
flushed and fsynced, so a crash loses at most the line being written (``aba rollout --out``, and
the lab's evaluation runs)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import IO, Any

RECORDS_FILE = "records.jsonl"


def read_records(path: Path) -> list[dict[str, Any]]:
    """The finished rollouts in ``path`` (a torn last line is dropped; duplicates keep the first)."""
    if not path.is_file():
        return []
    out, seen = [], set()
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line torn by a crash: that rollout runs again
        if isinstance(rec, dict) and "key" in rec and rec["key"] not in seen:
            seen.add(rec["key"])
            out.append(rec)
    return out


def repair_records(path: Path) -> None:
    """Drop a torn last line so new lines start on a fresh one."""
    if not path.is_file():
        return
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        path.write_bytes(data[: data.rfind(b"\n") + 1])


def write_line(f: IO[str], entry: dict[str, Any]) -> None:
    """One JSON line, flushed and fsynced (a crash loses at most the line being written)."""
    f.write(json.dumps(entry) + "\n")
    f.flush()
    os.fsync(f.fileno())
