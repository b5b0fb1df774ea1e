"""Two evaluations of the same rollouts, compared seed by seed: whether a change of code left the
behaviour as it was (``aba lab compare BEFORE AFTER``). A rollout is the same when its outcome
fields agree; wall times and latencies are left out, as they depend on the machine."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from aba.records import RECORDS_FILE, read_records

#: the fields of a record that say what happened in the rollout
OUTCOME = ("success", "subgoals", "steps", "reason", "chunks", "ood_chunks", "interventions", "feedback_requests",
           "descriptions")


def differences(before: list[dict[str, Any]], after: list[dict[str, Any]],
                fields: tuple[str, ...] = OUTCOME) -> dict[str, Any]:
    """The keys only one side has, and per shared key the outcome fields that differ."""
    a, b = {r["key"]: r for r in before}, {r["key"]: r for r in after}
    changed = {k: {f: (a[k].get(f), b[k].get(f)) for f in fields if _view(a[k].get(f)) != _view(b[k].get(f))}
               for k in sorted(a.keys() & b.keys())}
    return {"only_before": sorted(a.keys() - b.keys()), "only_after": sorted(b.keys() - a.keys()),
            "compared": len(a.keys() & b.keys()), "changed": {k: v for k, v in changed.items() if v}}


def _view(value: Any) -> Any:
    """A field as compared: a description's text, not when it was given."""
    if isinstance(value, list):
        return [{k: v for k, v in x.items() if not k.endswith(("_s", "_ms"))} if isinstance(x, dict) else x
                for x in value]
    return value


def compare_folders(before: Path, after: Path) -> dict[str, Any]:
    return differences(read_records(before / RECORDS_FILE), read_records(after / RECORDS_FILE))
