"""BENCHMARKS.md is what `aba lab report benchmarks` makes of the committed benchmark documents: a
document updated without regenerating the report (or a report edited by hand) fails here."""

from __future__ import annotations

from pathlib import Path

from aba_lab.report.benchmarks import render

from ..conftest import ROOT


def test_benchmarks_md_is_generated_from_the_measured_documents(monkeypatch) -> None:
    monkeypatch.chdir(ROOT)  # the report names its documents relative to the project root
    assert (ROOT / "BENCHMARKS.md").read_text() == render(Path("docs/results")), \
        "BENCHMARKS.md is out of date: run `aba lab report benchmarks`"


def test_a_missing_document_is_said_to_be_missing(tmp_path: Path) -> None:
    text = render(tmp_path)
    assert "Not measured yet" in text and "bench-stack.json" in text and "✓" not in text
