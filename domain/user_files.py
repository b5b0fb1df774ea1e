"""A user's files as given on the command line: files, or folders of them (a folder mounted into a
container holds a user's catalogue or correspondence files)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

#: the suffixes of a user's TOML and YAML files, as read from a folder
USER_FILE_SUFFIXES = (".toml", ".yaml", ".yml")


def user_files(paths: Sequence[str | Path]) -> list[Path]:
    """Each path as given, or for a folder the TOML and YAML files in it, by name."""
    out: list[Path] = []
    for p in map(Path, paths):
        out += sorted(f for f in p.iterdir() if f.suffix.lower() in USER_FILE_SUFFIXES) if p.is_dir() else [p]
    return out
