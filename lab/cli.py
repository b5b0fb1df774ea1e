"""The lab's command groups, added to ``aba`` by the ``aba.commands`` entry points (pyproject.toml):

* ``aba lab`` — the evaluation protocol and its bookkeeping: ``eval``, ``select``, ``report``,
  ``release-check``, ``summary``, ``layouts``, ``chaos``, and the pictures of the scenes (``render``,
  ``demo-video``, ``contact-sheet``);
* ``aba bench`` — the benchmarks behind BENCHMARKS.md, each printing (and writing) a JSON document.

Heavy modules are imported inside the commands, so ``aba --help`` stays quick.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from aba_domain.seeds import VALIDATION
from aba_lab.bench.aba.cli import command as bench_aba
from aba_lab.bench.deploy import command as bench_deploy
from aba_lab.bench.footprint import command as bench_footprint
from aba_lab.bench.stack.command import command as bench_stack
from aba_lab.bench.tools import command as bench_tools
from aba_lab.chaos.command import chaos
from aba_lab.eval.command import evaluate
from aba_lab.eval.selection import DEFAULT_SELECTION_SEED
from aba_lab.report.command import report_app
from services.sim import commands as sim_commands

console = Console(highlight=False)
lab_app = typer.Typer(help="The lab: the evaluation protocol, its reports and the release check.",
                      no_args_is_help=True)
bench_app = typer.Typer(help="Benchmarks of each part on this machine (prints JSON).", no_args_is_help=True)

lab_app.command("eval")(evaluate)
lab_app.add_typer(report_app, name="report")
lab_app.command("chaos")(chaos)
lab_app.command("render")(sim_commands.render)
lab_app.command("demo-video")(sim_commands.demo_video)
lab_app.command("contact-sheet")(sim_commands.contact_sheet)


def _write(doc: dict, out: Path | None) -> None:
    text = json.dumps(doc, indent=2)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text + "\n")
    typer.echo(text)


@lab_app.command()
def select(
    task: str = typer.Option(..., help="task of the training run"),
    run: Path = typer.Option(..., help="the training run's folder (aba train --out), with candidates/ from "
                             "--keep-every"),
    val_episodes: int = typer.Option(20, min=1, max=1000, help="Vanilla rollouts per ID condition per candidate"),
    val_seed: int = typer.Option(DEFAULT_SELECTION_SEED, min=0, help=f"first seed of the rollouts ({VALIDATION})"),
    val_workers: int = typer.Option(2, min=1, max=16, help="parallel rollout workers"),
) -> None:
    """Judge each kept candidate not judged yet by validation rollouts; the best goes to <run>/best/."""
    from aba_lab.eval.selection import Selector

    try:
        selector = Selector(task, run, val_episodes, seed=val_seed, workers=val_workers)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--val-seed/--task") from None
    if not selector.candidates():
        raise typer.BadParameter(f"no candidates in {run / 'candidates'} (train with --keep-every)", param_hint="--run")

    def judged(entry: dict, best: object) -> None:
        console.print(f"step {entry['step']}: " + ", ".join(f"{c} {k}/{val_episodes}"
                                                            for c, k in entry["successes"].items()))

    best = selector.run(on_judged=judged)
    if best is not None:
        console.print(f"best by validation rollouts: step {best.step} ({best.total}/{best.of}) in {run / 'best'}")


@lab_app.command()
def compare(
    before: Path = typer.Argument(..., help="a folder of records.jsonl (aba lab eval --out)"),
    after: Path = typer.Argument(..., help="the same rollouts, run again"),
) -> None:
    """Whether two runs of the same rollouts behaved alike, seed by seed (outcome fields); exit 1 if not."""
    from aba_lab.eval.compare import compare_folders

    d = compare_folders(before, after)
    console.print(f"{d['compared']} rollouts in both; {len(d['changed'])} differ; only in {before}: "
                  f"{len(d['only_before'])}; only in {after}: {len(d['only_after'])}")
    for key, fields in list(d["changed"].items())[:20]:
        console.print(f"  {key}: " + ", ".join(f"{f} {x!r} → {y!r}" for f, (x, y) in fields.items()), markup=False)
    if d["changed"] or d["only_before"] or d["only_after"] or not d["compared"]:
        raise typer.Exit(1)


@lab_app.command("release-check")
def release_check(
    records: Path = typer.Option(Path("docs") / "results" / "eval" / "records.jsonl", help="RESULTS.md's records"),
    results_md: Path = typer.Option(Path("RESULTS.md"), help="the results report"),
    checkpoints: Path = typer.Option(Path("checkpoints"), help="the shipped checkpoints (one folder per task)"),
) -> None:
    """Fail unless RESULTS.md was written from test-split rollouts of the shipped checkpoints."""
    from aba.records import read_records
    from aba_lab.release import release_problems

    for path in (records, results_md):
        if not path.is_file():
            raise typer.BadParameter(f"{path}: no such file")
    problems = release_problems(read_records(records), results_md.read_text(), checkpoints)
    for p in problems[:20]:
        console.print(f"[red]✗[/] {p}", markup=True)
    if len(problems) > 20:
        console.print(f"… and {len(problems) - 20} more")
    if problems:
        raise typer.Exit(1)
    console.print(f"[green]✓[/] {results_md} comes from {records}: test-split rollouts of the shipped checkpoints")


@lab_app.command()
def summary(
    folders: list[Path] = typer.Argument(..., help="record folders (records.jsonl) and/or selection runs "
                                         "(selection.jsonl)"),
    as_json: bool = typer.Option(False, "--json", help="rows as JSON instead of Markdown"),
) -> None:
    """Success per cell of record folders on any split (validation, tuning), as a Markdown table."""
    from aba_lab.report.summary import main_json, summarize

    try:
        typer.echo(main_json(folders) if as_json else summarize(folders))
    except FileNotFoundError as exc:
        raise typer.BadParameter(str(exc), param_hint="FOLDERS") from None


@lab_app.command()
def layouts(
    folders: list[Path] = typer.Argument(..., help="record folders (records.jsonl)"),
    task: str = typer.Option("object-in-cup", help="task of the records to read"),
    condition: str = typer.Option(..., help="condition of the records to read"),
    method: str = typer.Option("vanilla", help="method of the records to read"),
    bins: int = typer.Option(5, min=1, max=50, help="bins of the object's x"),
    out: Path | None = typer.Option(None, help="PNG: x against yaw, failures marked"),
    frames: Path | None = typer.Option(None, help="PNG or JPEG: the cameras around the closing of the fingers, one "
                                       "row per --frame-seed (needs the first folder's recordings)"),
    frame_seed: list[int] = typer.Option([], help="seed to show in --frames (repeatable)"),
) -> None:
    """Where in the layout rollouts fail: success per bin of the object's initial x (from each
    record's seed), a scatter of x against yaw, and, from recordings, where the fingers closed."""
    from aba_lab.report.layouts import bin_table, closing_sheet, grasp_table, plot
    from aba_lab.report.layouts import layouts as read_layouts

    try:
        rows = read_layouts(folders, task, condition, method)
    except FileNotFoundError as exc:
        raise typer.BadParameter(str(exc), param_hint="FOLDERS") from None
    typer.echo(bin_table(rows, bins))
    grasps = grasp_table(rows)
    if grasps:
        typer.echo("\nWhere the fingers closed (from the folders' recordings, `aba lab eval --record all`):\n")
        typer.echo(grasps)
    if out is not None:
        plot(rows, out, f"{task} / {condition} / {method}: initial layout against success")
        typer.echo(f"wrote {out}")
    if frames is not None:
        first = {r.seed: r for r in rows if r.folder == str(folders[0])}
        unknown = [s for s in frame_seed if s not in first]
        recs = [(f"{s} {'success' if first[s].success else 'failure'}", first[s].recording)
                for s in frame_seed if s in first]
        missing = [str(p) for _, p in recs if not p.is_file()] + [f"seed {s}: no record" for s in unknown]
        if not frame_seed or missing:
            raise typer.BadParameter(f"no recording {missing}" if missing else "name seeds with --frame-seed",
                                     param_hint="--frames")
        try:
            typer.echo(f"wrote {closing_sheet(recs, frames)}")
        except ValueError as exc:
            raise typer.BadParameter(str(exc), param_hint="--frame-seed") from None


bench_app.command("aba")(bench_aba)
bench_app.command("stack")(bench_stack)
bench_app.command("tools")(bench_tools)
bench_app.command("deploy")(bench_deploy)
bench_app.command("footprint")(bench_footprint)


@bench_app.command("codec")
def bench_codec(
    repeat: int = typer.Option(31, min=1, help="timeit runs per figure"),
    number: int = typer.Option(200, min=1, help="calls per run"),
    out: Path | None = typer.Option(None, help="also write the JSON document here"),
) -> None:
    """Encode and decode µs per message class of the wire codec."""
    from aba_lab.bench.codec import run

    _write(run(repeat, number), out)


@bench_app.command("sim")
def bench_sim(
    demos: int = typer.Option(3, min=1, help="scripted demonstrations timed per task"),
    image_size: int = typer.Option(96, min=8, max=640, help="camera resolution (square)"),
    as_json: bool = typer.Option(False, "--json", help="print one JSON document instead of a table"),
) -> None:
    """Physics steps/s, renders/s and demonstrations/min of the simulator on this machine."""
    from aba_lab.bench.sim import run_benchmark

    result = run_benchmark(image_size=image_size, demos=demos, verbose=not as_json)
    if as_json:
        typer.echo(json.dumps(result, indent=2))


@bench_app.command("matcher")
def bench_matcher(
    data: Path = typer.Option(Path("data"), help="folder of the <task>.zarr datasets"),
    queries: int = typer.Option(50, min=1, max=10_000, help="OOD queries timed per task and backend"),
    frames: int = typer.Option(64, min=1, max=10_000, help="dataset frames the cv segmentation is scored on"),
    ood: bool = typer.Option(True, help="also score the cv segmentation on simulated frames of every condition"),
    latency: bool = typer.Option(True, help="time the matcher at the full candidate count"),
    segmentation: bool = typer.Option(True, help="score the cv backend against the simulator's masks"),
) -> None:
    """Matcher latency at the full candidate count and the cv backend's mIoU, on the datasets."""
    from aba_lab.bench.matcher import run

    typer.echo(json.dumps(run(data, queries, frames, ood, latency, segmentation), indent=2))


@bench_app.command("policy")
def bench_policy(
    ckpt: Annotated[Path | None, typer.Option(help="Checkpoint directory (random weights if omitted).")] = None,
    iters: Annotated[int, typer.Option(min=1, help="Timed action chunks.")] = 100,
    threads: Annotated[int, typer.Option(min=1, help="torch threads (default 1, as the policy service uses).")] = 1,
    backend: Annotated[str, typer.Option(help="torch, onnx (ONNX Runtime), openvino, both (torch and onnx) or all "
                                              "(the three); several are interleaved in one run, their actions "
                                              "compared with the first's.")] = "all",
    out: Annotated[Path | None, typer.Option(help="also write the JSON document here")] = None,
) -> None:
    """Time action-chunk inference (encode To observations + DDIM) on CPU; prints JSON."""
    from aba_lab.bench.policy import run_benchmark
    from services.policy.checkpoint import CheckpointError

    backends = {"torch": ("torch",), "onnx": ("onnx",), "openvino": ("openvino",), "both": ("torch", "onnx"),
                "all": ("torch", "onnx", "openvino")}.get(backend)
    if backends is None:
        raise typer.BadParameter("torch, onnx, openvino, both or all", param_hint="--backend")
    try:
        result = run_benchmark(ckpt, iters=iters, num_threads=threads, backends=backends)
    except CheckpointError as exc:
        raise typer.BadParameter(str(exc), param_hint="--ckpt") from exc
    _write(result, out)
