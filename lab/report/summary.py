"""``aba lab summary``: success per cell of record folders, on any split, as a Markdown table.

RESULTS.md is the test-split report; this is how validation and tuning runs (checkpoint
candidates, confirmations, ablations) are read and filed under ``docs/results/``:

    aba lab summary docs/results/validation/cup-400-4k-confirm docs/results/validation/cup-shipped-confirm

One row per (folder, policy, task, condition, method): the split and seed range the rollouts
used, the policy (weights' sha256 prefix @ training step), successes / rollouts and the Wilson
95 % interval. The ``selection.jsonl`` of an ``aba lab select`` run is read too.
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from aba.records import RECORDS_FILE, read_records
from aba_domain.seeds import split_of
from aba_lab.eval.selection import SELECTION_FILE, read_selection
from aba_lab.report.text import fmt_rate, md_table


def _policy(rec: dict[str, Any]) -> str:
    p = rec.get("policy") or {}
    return f"`{p.get('sha256', '?')}`@{p.get('step', '?')}" if p else "?"


def record_rows(folder: Path) -> list[list[str]]:
    """The table rows of one folder's ``records.jsonl``."""
    cells: dict[tuple[str, str, str, str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in read_records(Path(folder) / RECORDS_FILE):
        cells[(_policy(r), r["task"], r["condition"], r.get("variant", r.get("method", "?")),
               str(r.get("split") or split_of(int(r["seed"]))))].append(r)
    rows = []
    for (policy, task, cond, method, split), rs in sorted(cells.items()):
        seeds = sorted(int(r["seed"]) for r in rs)
        k = sum(1 for r in rs if r["success"])
        rows.append([str(folder), split, f"{seeds[0]}–{seeds[-1]}", policy, task, cond, method,
                     fmt_rate(k, len(rs), True)])
    return rows


def selection_rows(folder: Path) -> list[list[str]]:
    """One row per judged checkpoint of an ``aba lab select`` run in ``folder``."""
    rows = []
    for e in read_selection(folder):
        s = ", ".join(f"{c} {fmt_rate(k, int(e['episodes']), True)}" for c, k in e["successes"].items())
        rows.append([str(folder), str(e.get("split", "?")), "–".join(str(x) for x in e.get("seeds", [])),
                     f"`{e.get('sha256', '?')}`@{e['step']}", s, f"{e['total']}/{e['of']}"])
    return rows


def summarize(folders: Sequence[Path]) -> str:
    """The Markdown summary of ``folders`` (record folders and/or selection runs)."""
    out = []
    sel = [row for f in folders for row in selection_rows(Path(f))]
    if sel:
        out += ["Checkpoint candidates judged by Vanilla rollouts (`aba lab select`):\n",
                md_table(["run", "split", "seeds", "policy", "success per ID condition", "total"], sel,
                         align="lllllr"), ""]
    rec = [row for f in folders for row in record_rows(Path(f))]
    if rec:
        out += [md_table(["records", "split", "seeds", "policy", "task", "condition", "method",
                          "success [Wilson 95 %] (k/n)"], rec, align="lllllllr"), ""]
    missing = [str(f) for f in folders if not (Path(f) / RECORDS_FILE).is_file()
               and not (Path(f) / SELECTION_FILE).is_file()]
    if missing:
        raise FileNotFoundError(f"no {RECORDS_FILE} or {SELECTION_FILE} in: {', '.join(missing)}")
    return "\n".join(out)


def main_json(folders: Sequence[Path]) -> str:
    """The same rows as JSON (for scripts)."""
    return json.dumps({"records": [row for f in folders for row in record_rows(Path(f))],
                       "selection": [row for f in folders for row in selection_rows(Path(f))]}, indent=1)
