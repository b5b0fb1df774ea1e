"""The release check: RESULTS.md may only come from test-split rollouts of the shipped checkpoints.

``aba lab release-check`` (and ``tests/unit/test_release.py``) fail when

* a record of RESULTS.md's records is not from the test split (:mod:`aba_domain.seeds`), or its
  ``split`` disagrees with its seed;
* a record ran with another policy than the checkpoint shipped for its task (the weights' sha256
  prefix and training step that each record names, against ``checkpoints/<task>/config.json``);
* a (task, condition, method, seed) appears twice;
* RESULTS.md does not name the digest of exactly these records (it was written from others).

The report refuses non-test records itself (:func:`non_test_records`), so a RESULTS.md from
validation seeds cannot be written in the first place.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from aba_domain.seeds import TEST, split_of
from aba_lab.eval.protocol import policy_identity

RECORDS = Path("docs") / "results" / "eval" / "records.jsonl"
DIGEST_LINE = re.compile(r"Records digest: `([0-9a-f]{16})`")


class ReleaseError(ValueError):
    """Records that a results report may not be made from (the message says which and why)."""


def records_digest(records: Iterable[dict[str, Any]]) -> str:
    """sha256 (16 hex) of the records, independent of their order."""
    lines = sorted(json.dumps(r, sort_keys=True) for r in records)
    return hashlib.sha256("\n".join(lines).encode()).hexdigest()[:16]


def non_test_records(records: Iterable[dict[str, Any]]) -> list[str]:
    """Keys of the records that are not test-split rollouts (or whose ``split`` and seed disagree)."""
    bad = []
    for r in records:
        seed = int(r.get("seed", -1))
        if seed not in TEST or r.get("split", split_of(seed)) != TEST.name:
            bad.append(f"{r.get('key', '?')} (split {r.get('split', split_of(seed))!r}, seed {seed})")
    return bad


def refuse_non_test(records: list[dict[str, Any]]) -> None:
    """``ReleaseError`` when any record is not a test-split rollout."""
    bad = non_test_records(records)
    if bad:
        shown = "; ".join(bad[:5]) + (f" and {len(bad) - 5} more" if len(bad) > 5 else "")
        raise ReleaseError(f"{len(bad)} of {len(records)} records are not from the test split {TEST}: {shown}. "
                           "A results report is made from `aba lab eval --split test` records only; validation "
                           "records belong in docs/results/validation/ or docs/results/tuning/")


def release_problems(records: list[dict[str, Any]], results_md: str, checkpoints: Path) -> list[str]:
    """Everything that makes ``results_md`` (its text) not a release of ``checkpoints``; [] when it is."""
    problems = [f"not a test-split record: {k}" for k in non_test_records(records)]
    keys = [r.get("key") for r in records]
    problems += [f"recorded twice: {k}" for k in sorted({k for k in keys if keys.count(k) > 1})]
    shipped: dict[str, dict[str, Any]] = {}
    for r in records:
        task = r.get("task", "")
        if task not in shipped:
            shipped[task] = policy_identity(Path(checkpoints) / task)
        if r.get("policy") != shipped[task]:
            problems.append(f"{r.get('key')}: ran with policy {r.get('policy')}, the shipped {task} checkpoint is "
                            f"{shipped[task]}")
    m = DIGEST_LINE.search(results_md)
    if m is None:
        problems.append("RESULTS.md names no records digest")
    elif m.group(1) != records_digest(records):
        problems.append(f"RESULTS.md was written from other records (digest {m.group(1)}, these records "
                        f"{records_digest(records)})")
    return problems
