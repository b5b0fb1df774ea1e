"""``aba lab report``: the one way the generated reports are written, each from measured documents.

* ``results`` — RESULTS.md, its tables and figures, from an evaluation's records (:mod:`.markdown`);
* ``benchmarks`` — BENCHMARKS.md from ``docs/results/bench-*.json`` (:mod:`.benchmarks`);
* ``reliability`` — RELIABILITY.md from ``chaos.json`` (:mod:`aba_lab.chaos.report`);
* ``memory`` — the expert memory's SUMMARY.md from its records (:mod:`aba_lab.eval.memory`).
"""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from aba.records import RECORDS_FILE, read_records
from aba.system import command_line

console = Console(highlight=False)
report_app = typer.Typer(help="Write a generated report from measured documents.", no_args_is_help=True)


@report_app.command()
def results(
    out: Path = typer.Option(Path("docs") / "results" / "eval", help="the evaluation's folder (records.jsonl, "
                             "invocations.jsonl)"),
    tasks: list[str] | None = typer.Option(None, "--tasks", help="only these tasks [default: every task recorded]"),
    conditions: list[str] | None = typer.Option(None, "--conditions", help="only these conditions"),
    method_names: list[str] | None = typer.Option(None, "--methods", help="only these methods (registry names)"),
    results_md: Path = typer.Option(Path("RESULTS.md"), help="where to write the results report"),
    figures: Path = typer.Option(Path("docs") / "results" / "eval", help="where to write its PNGs and CSVs"),
    previous: Path | None = typer.Option(None, "--previous", help="the test records.jsonl of the checkpoints these "
                                         "replaced: the report compares them"),
) -> None:
    """RESULTS.md, tables and plots from every record of the chosen cells in <out>/records.jsonl."""
    from aba_lab.eval.protocol import read_invocations
    from aba_lab.release import ReleaseError
    from aba_lab.report import write_report

    records = [r for r in read_records(out / RECORDS_FILE)
               if (not tasks or r["task"] in tasks) and (not conditions or r["condition"] in conditions)
               and (not method_names or r["variant"] in method_names)]
    if not records:
        raise typer.BadParameter(f"no records of the chosen cells in {out / RECORDS_FILE}", param_hint="--out")
    before = None
    if previous is not None:
        before = read_records(previous)
        if not before:
            raise typer.BadParameter(f"no records in {previous}", param_hint="--previous")
    try:
        path = write_report(records, results_md, figures, command=command_line(), invocations=read_invocations(out),
                            previous=before)
    except ReleaseError as exc:
        console.print(f"[red]error:[/] {exc}")
        raise typer.Exit(1) from None
    console.print(f"report: {path}; figures and tables in {figures}")


@report_app.command()
def benchmarks(
    results: Path = typer.Option(Path("docs") / "results", help="folder of the bench-*.json documents"),
    out: Path = typer.Option(Path("BENCHMARKS.md"), help="where to write the report"),
) -> None:
    """BENCHMARKS.md from the measured benchmark documents, with the targets as checks."""
    from aba_lab.report.benchmarks import render

    text = render(results)
    out.write_text(text)
    console.print(f"wrote {out} ({text.count(chr(10))} lines) from {results}")


@report_app.command()
def reliability(
    out: Path = typer.Option(Path("docs/results/reliability"), help="folder of chaos.json (aba lab chaos --out)"),
    report: Path = typer.Option(Path("RELIABILITY.md"), help="where to write the report"),
) -> None:
    """RELIABILITY.md from <out>/chaos.json, with its checks."""
    from aba_lab.chaos.report import write_report

    doc_path = out / "chaos.json"
    if not doc_path.is_file():
        raise typer.BadParameter(f"{doc_path} does not exist: run `aba lab chaos --out {out}` first", param_hint="--out")
    for what, ok, figure in write_report(doc_path, report):
        mark = "[dim]not run[/]" if ok is None else "[green]pass[/]" if ok else "[red]FAIL[/]"
        console.print(f"  {mark}  {what}: {figure}")
    console.print(f"wrote {report}")


@report_app.command()
def memory(
    out: Path = typer.Option(..., help="the folder of `aba lab eval --expert-memory --out`"),
    catalog: list[Path] | None = typer.Option(None, "--catalog", help="extra catalogue file (TOML/YAML), repeatable"),
    expert_file: list[Path] | None = typer.Option(None, "--expert-file", help="extra oracle correspondence file"),
) -> None:
    """<out>/SUMMARY.md from the expert memory's evaluation records."""
    from aba_lab.eval.memory import write_summary

    try:
        path = write_summary(out, catalog or [], expert_file or [], command=command_line())
    except RuntimeError as exc:
        raise typer.BadParameter(str(exc), param_hint="--out") from None
    console.print(f"summary: {path}")


@report_app.command()
def readme(
    path: Path = typer.Option(Path("README.md"), help="the README whose generated blocks to rewrite"),
) -> None:
    """README.md's generated blocks: the headline results (from RESULTS.md) and the layout's sizes."""
    from aba_lab.report.readme import render

    try:
        text = render(path.read_text(), path.resolve().parent)
    except (OSError, ValueError, IndexError) as exc:
        raise typer.BadParameter(str(exc), param_hint="--path") from None
    path.write_text(text)
    console.print(f"wrote the generated blocks of {path}")
