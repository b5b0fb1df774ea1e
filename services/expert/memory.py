"""Correspondence memory: the descriptions a person gave, per task and OOD object, kept across
episodes so that the same object is not asked about again.

One SQLite file (stdlib ``sqlite3``), one row per ``(task, object)``: the description in force,
when it was last written (``updated_at``, unix seconds), how many questions it answered since
(``uses``) and whether it is ``settled``: the person, asked again with it in force because the
retrieved set's modes still disagreed (``high-entropy``), had nothing to add. A settled entry
answers that same question in later episodes too; writing another description unsettles it.
Every write is one transaction, so a crash leaves either the old row or the new one. A file of
schema v1 (before ``settled``) is upgraded in place, in one transaction. A file that is not a
readable memory (not SQLite, another program's database, a newer schema) is refused with
:class:`MemoryFileError` naming the file; it is never modified, moved or deleted.
Several processes may share a file (SQLite's locking; a writer waits up to ``timeout_s``), and
one instance may be used from several threads.

Object labels are compared after normalisation (lower case, single spaces), as the language's
parser does; descriptions are stored as given. ``path=None`` keeps the memory in this process only.
"""

from __future__ import annotations

import os
import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from aba_proto.language import LanguageError, parse

SCHEMA_VERSION = 2
_TABLE = "correspondences"


class MemoryFileError(ValueError):
    """The memory file cannot be opened or read; the message names it and what to do."""


@dataclass(frozen=True)
class MemoryEntry:
    """One remembered correspondence. ``updated_at``: unix time (s) of the last write; ``uses``:
    questions answered from it since it was written; ``settled``: the person had nothing to add
    to it when the modes still disagreed (see the module docstring)."""

    task: str
    obj: str
    description: str
    updated_at: float
    uses: int
    settled: bool = False


def normalise_label(label: str) -> str:
    """``" Jenga  Block"`` → ``"jenga block"`` (the key objects are stored under)."""
    return " ".join(str(label).lower().split())


def check_description(description: str) -> str:
    """``description`` stripped, if the project's parser accepts it and it names a correspondence;
    else ``ValueError`` with the parser's message (``pass`` and empty text name none)."""
    text = str(description).strip()
    try:
        corr = parse(text)
    except LanguageError as exc:
        raise ValueError(str(exc)) from None
    if corr.is_pass:
        raise ValueError("'pass' names no correspondence; there is nothing to remember")
    return text


def _owner_only(path: Path) -> None:
    """Create ``path`` mode 0600, or make an existing file of ours 0600 (it holds what people said;
    SQLite gives its journal the database's mode)."""
    try:
        os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
    except FileExistsError:
        if path.stat().st_uid == os.getuid() and path.stat().st_mode & 0o077:
            os.chmod(path, 0o600)
    except OSError as exc:
        raise MemoryFileError(f"{path}: cannot create the correspondence memory ({exc})") from None


class CorrespondenceMemory:
    """Remembered descriptions per ``(task, object)``; see the module docstring."""

    def __init__(self, path: Path | None, timeout_s: float = 5.0) -> None:
        self.path = None if path is None else Path(path)
        self._lock = threading.Lock()
        where = ":memory:" if self.path is None else str(self.path)
        if self.path is not None:
            if self.path.is_dir():
                raise MemoryFileError(f"{self.path}: is a folder, not a correspondence memory file")
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise MemoryFileError(f"{self.path}: cannot create its folder ({exc})") from None
            _owner_only(self.path)
        try:
            self._db = sqlite3.connect(where, timeout=timeout_s, check_same_thread=False, isolation_level=None)
        except sqlite3.Error as exc:
            raise MemoryFileError(f"{where}: cannot open the correspondence memory ({exc})") from None
        try:
            self._open()
        except sqlite3.Error as exc:
            self._db.close()
            raise MemoryFileError(f"{where}: not a readable correspondence memory ({exc}); move it aside or "
                                  "run without it (--no-memory); it was left as it is") from None
        except MemoryFileError:
            self._db.close()
            raise

    def _open(self) -> None:
        """Check the schema of an existing file, or create it in an empty one (one transaction)."""
        db = self._db
        db.execute("BEGIN IMMEDIATE")
        try:
            tables = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
            version = db.execute("PRAGMA user_version").fetchone()[0]
            if not tables:
                db.execute(f"CREATE TABLE {_TABLE} (task TEXT NOT NULL, obj TEXT NOT NULL, description TEXT NOT NULL,"
                           " updated_at REAL NOT NULL, uses INTEGER NOT NULL DEFAULT 0,"
                           " settled INTEGER NOT NULL DEFAULT 0, PRIMARY KEY (task, obj))")
                db.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
            elif _TABLE in tables and version == 1:  # v1 → v2: nothing was settled yet
                db.execute(f"ALTER TABLE {_TABLE} ADD COLUMN settled INTEGER NOT NULL DEFAULT 0")
                db.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
            elif _TABLE not in tables or version != SCHEMA_VERSION:
                where = self.path or ":memory:"
                raise MemoryFileError(f"{where}: a SQLite database, but not a correspondence memory of schema "
                                      f"v{SCHEMA_VERSION} (tables {sorted(tables)}, user_version {version}); it "
                                      "was left as it is")
            db.execute("COMMIT")
        except BaseException:
            db.execute("ROLLBACK")
            raise

    def _run(self, sql: str, args: tuple = ()) -> sqlite3.Cursor:
        """One statement in its own transaction, under the lock; read errors name the file."""
        with self._lock:
            try:
                return self._db.execute(sql, args)
            except sqlite3.Error as exc:
                raise MemoryFileError(f"{self.path or ':memory:'}: correspondence memory failed ({exc})") from None

    def recall(self, task: str, obj: str) -> str | None:
        """The description remembered for ``obj`` in ``task``, or None."""
        entry = self.lookup(task, obj)
        return None if entry is None else entry.description

    def lookup(self, task: str, obj: str) -> MemoryEntry | None:
        """The whole entry for ``obj`` in ``task``, or None."""
        row = self._run(f"SELECT task, obj, description, updated_at, uses, settled FROM {_TABLE} "
                        "WHERE task = ? AND obj = ?", (task, normalise_label(obj))).fetchone()
        return None if row is None else _entry(row)

    def remember(self, task: str, obj: str, description: str) -> None:
        """Keep ``description`` for ``obj`` in ``task``, replacing what was there (``uses`` restarts at
        0 and the entry is unsettled unless the text is the same). ``ValueError`` with the parser's
        message when it does not parse, or is ``pass``."""
        if not str(task).strip() or not normalise_label(obj):
            raise ValueError("task and object must be non-empty")
        text = check_description(description)
        self._run(f"INSERT INTO {_TABLE} (task, obj, description, updated_at, uses) VALUES (?, ?, ?, ?, 0) "
                  "ON CONFLICT (task, obj) DO UPDATE SET description = excluded.description, "
                  "updated_at = excluded.updated_at, "
                  f"uses = CASE WHEN {_TABLE}.description = excluded.description THEN {_TABLE}.uses ELSE 0 END, "
                  f"settled = CASE WHEN {_TABLE}.description = excluded.description THEN {_TABLE}.settled ELSE 0 END",
                  (task, normalise_label(obj), text, time.time()))

    def settle(self, task: str, obj: str, description: str, settled: bool = True) -> bool:
        """Mark the entry settled (or not): only while ``description`` is still the one remembered
        (an answer about an older text settles nothing). True when an entry changed."""
        cur = self._run(f"UPDATE {_TABLE} SET settled = ? WHERE task = ? AND obj = ? AND description = ?",
                        (int(settled), task, normalise_label(obj), str(description).strip()))
        return cur.rowcount > 0

    def mark_used(self, task: str, obj: str) -> None:
        """Count one question answered from the entry (no-op when there is none)."""
        self._run(f"UPDATE {_TABLE} SET uses = uses + 1 WHERE task = ? AND obj = ?", (task, normalise_label(obj)))

    def forget(self, task: str, obj: str) -> bool:
        """Drop the entry; True when there was one."""
        cur = self._run(f"DELETE FROM {_TABLE} WHERE task = ? AND obj = ?", (task, normalise_label(obj)))
        return cur.rowcount > 0

    def entries(self) -> list[MemoryEntry]:
        """Every entry, by task then object."""
        rows = self._run(f"SELECT task, obj, description, updated_at, uses, settled FROM {_TABLE} "
                         "ORDER BY task, obj").fetchall()
        return [_entry(r) for r in rows]

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def __enter__(self) -> CorrespondenceMemory:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _entry(row: tuple) -> MemoryEntry:
    task, obj, description, updated_at, uses, settled = row
    return MemoryEntry(str(task), str(obj), str(description), float(updated_at), int(uses), bool(settled))
