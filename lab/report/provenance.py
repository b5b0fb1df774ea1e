"""Where a report comes from: the code's git commit and tree state, the machine, the date, and the
``aba lab eval`` invocations that wrote the records."""

from __future__ import annotations

import datetime
import os
import platform
import subprocess
from collections.abc import Sequence
from pathlib import Path
from typing import Any


def git_output(args: Sequence[str], cwd: Path) -> str | None:
    """``git ARGS`` in ``cwd``: its output, stripped; None where git fails or is missing."""
    try:
        out = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def provenance() -> dict[str, str]:
    """Git commit and tree state of this code, the machine and the date (UTC, to the minute)."""
    from importlib import metadata

    root = Path(__file__).resolve().parents[2]  # the repository
    commit = git_output(["rev-parse", "--short", "HEAD"], root)
    status = git_output(["status", "--porcelain", "--untracked-files=no"], root)
    if commit is None:
        git = "unknown (not a git checkout)"
    elif status:
        git = f"`{commit}`, working tree dirty ({len(status.splitlines())} modified tracked file(s))"
    else:
        git = f"`{commit}`, working tree clean"
    try:
        torch = metadata.version("torch")
    except metadata.PackageNotFoundError:
        torch = "not installed"
    return {
        "git": git,
        "machine": f"{os.cpu_count()} CPU cores, {platform.platform()}, Python {platform.python_version()}, torch {torch}",
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
    }


def invocation_lines(invocations: Sequence[dict[str, Any]]) -> list[str]:
    """The Markdown table of the evaluation runs (``invocations.jsonl`` rows; ``wall_s`` in seconds)."""
    lines = ["The evaluation runs that wrote these records (from `invocations.jsonl`, wall-clock on this machine):\n",
             "| started (UTC) | command | git | workers | rollouts run | wall |",
             "|---|---|---|---:|---:|---:|"]
    for inv in invocations:
        lines.append(f"| {inv.get('started', '')} | `{inv.get('command', '')}` | {inv.get('git', '')} | "
                     f"{inv.get('workers', '')} | {inv.get('rollouts_run', '')} | "
                     f"{float(inv.get('wall_s', 0)) / 60:.1f} min |")
    return [*lines, ""]
