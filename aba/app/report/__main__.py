"""``python -m aba.app.report RECORDS``: RESULTS.md and the figures from a records.jsonl (a
convenience for looking at a report; ``aba eval --report-only`` is the command that filters the
records and names the evaluation runs)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from .markdown import write_report


def main(argv: Sequence[str] | None = None) -> None:  # pragma: no cover - a convenience for looking at a report
    from ..evaluate import read_records

    p = argparse.ArgumentParser(description="write RESULTS.md and figures from a records.jsonl")
    p.add_argument("records", type=Path)
    p.add_argument("--results-md", type=Path, default=Path("RESULTS.md"))
    p.add_argument("--figures", type=Path, default=Path("docs/results/eval"))
    a = p.parse_args(argv)
    print(write_report(read_records(a.records), a.results_md, a.figures, "python -m aba.app.report " + " ".join(sys.argv[1:])))


if __name__ == "__main__":  # pragma: no cover
    main()
