"""What changed with new checkpoints: this report's test records against the test records of the
checkpoints they replaced (``aba lab report results --previous FILE``), on the cells both have.

Both sides are test-split records, each from its own checkpoint's single use of the test seeds,
so the comparison is between two honest measurements (same seeds, same conditions, same code
path); the interval of each side is shown, and a change is called significant only where the two
95 % intervals do not overlap.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from aba_lab.release import refuse_non_test
from aba_lab.report.records import Data
from aba_lab.report.stats import wilson
from aba_lab.report.text import fmt_rate, label, md_table


def _policies(d: Data, task: str) -> str:
    ps = sorted({(str(p.get("sha256", "")), str(p.get("step", ""))) for r in d.rolls if r.task == task
                 and (p := r.raw.get("policy"))})
    return ", ".join(f"`{sha}` step {step}" for sha, step in ps) or "?"


def previous_section(d: Data, previous: Sequence[dict[str, Any]]) -> list[str]:
    """The Markdown section comparing ``d`` with the ``previous`` records, per task whose policy changed."""
    refuse_non_test(previous)
    old = Data(previous)
    lines = ["## Compared with the previous checkpoints\n",
             "The test records of the checkpoints these replaced (their own single use of the test seeds), on the "
             "cells both sets of records have. A change is marked significant (*) where the two Wilson 95 % "
             "intervals do not overlap.\n"]
    any_task = False
    for t in d.tasks:
        if t not in old.tasks or _policies(d, t) == _policies(old, t):
            continue
        any_task = True
        rows = []
        for c in d.conditions[t]:
            for v in d.variants:
                new_rs, old_rs = d.cells.get((t, c, v), []), old.cells.get((t, c, v), [])
                if not new_rs or not old_rs:
                    continue
                (kn, nn), (ko, no) = d.rate(new_rs), old.rate(old_rs)
                (lo_n, hi_n), (lo_o, hi_o) = wilson(kn, nn), wilson(ko, no)
                delta = 100 * (kn / nn - ko / no)
                mark = "*" if lo_n > hi_o or hi_n < lo_o else ""
                rows.append([f"`{c}`", d.group_of[(t, c)], label(v), fmt_rate(ko, no, True), fmt_rate(kn, nn, True),
                             f"{delta:+.0f}{mark}"])
        lines += [f"**{t}**: previous {_policies(old, t)} → now {_policies(d, t)}\n",
                  md_table(["condition", "group", "method", "previous", "now", "Δ pts"], rows, align="lllrrr"), ""]
    if not any_task:
        lines.append("No task's policy differs from the previous records.\n")
    return lines
