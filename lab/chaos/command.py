"""``aba lab chaos``: start a supervised system, fuzz every key, load it with several controllers,
then run episodes while killing its services; write ``<out>/chaos.json`` after each phase
(``aba lab report reliability`` writes ``RELIABILITY.md`` from it: :mod:`aba_lab.chaos.report`).

Phases, in this order on one system (so the fuzz's RSS growth is measured on processes that have
not been restarted, and the restarts come last): ``fuzz`` (:mod:`.fuzz`), ``load`` (:mod:`.load`),
``faults`` (:mod:`.faults`). ``--skip`` leaves a phase out; a phase that is left out keeps what an
earlier run wrote for it in ``chaos.json``.
"""

from __future__ import annotations

import json
import os
import uuid
from pathlib import Path

import typer
from rich.console import Console

from aba.cli.options import with_settings
from aba.system import command_line
from aba_domain.seeds import VALIDATION, split_of
from aba_lab.report.provenance import provenance
from aba_runtime.launcher import Launcher, LaunchError
from aba_runtime.retry import RetryPolicy
from aba_runtime.supervision import RestartPolicy, default_specs
from aba_runtime.transport import client_config, free_port, open_session

console = Console(highlight=False, stderr=True)
PHASES = ("fuzz", "load", "faults")


def _parse_episodes(values: list[str]) -> list[tuple[str, str, str]]:
    from aba.system import InputError, check_inputs

    out = []
    for v in values:
        parts = v.split("/")
        if len(parts) != 3:
            raise typer.BadParameter(f"{v!r}: write TASK/CONDITION/METHOD, e.g. object-in-cup/pencil/aba",
                                     param_hint="--episode")
        task, condition, method = parts
        try:
            check_inputs(task, [condition], [method])
        except InputError as exc:
            raise typer.BadParameter(f"{v!r}: {exc}", param_hint="--episode") from None
        out.append((task, condition, method))
    return out


@with_settings(RetryPolicy, param="retry")
def chaos(
    out: Path = typer.Option(Path("docs/results/reliability"), help="folder of chaos.json (and the services' log)"),
    skip: list[str] = typer.Option([], "--skip", help="leave out a phase: fuzz, load or faults (repeatable)"),
    faults: int = typer.Option(50, min=1, max=10_000, help="SIGKILLs to inject"),
    every: float = typer.Option(8.0, min=0.5, max=3600, help="mean seconds between two SIGKILLs (±50 % jitter)"),
    max_minutes: float = typer.Option(30.0, min=0.5, max=24 * 60, help="bound on the fault phase (minutes)"),
    episode: list[str] = typer.Option(["object-in-cup/pencil/aba", "object-in-cup/battery/aba"], "--episode",
                                      help="TASK/CONDITION/METHOD the fault phase cycles through (repeatable)"),
    seed: int = typer.Option(6000, min=VALIDATION.start, max=VALIDATION.stop - 1,
                             help="first episode seed and the fuzz/fault RNG seed (validation split)"),
    matchers: int = typer.Option(2, min=1, max=16, help="matcher worker processes"),
    fuzz_per_key: int = typer.Option(10_000, min=1, max=1_000_000, help="malformed messages per key"),
    load: str = typer.Option("1,2,4", help="controllers per load level, comma-separated"),
    load_seconds: float = typer.Option(30.0, min=1.0, max=3600, help="seconds per load level"),
    checkpoints: Path = typer.Option(Path("checkpoints"), help="policy checkpoints (one folder per task)"),
    cpus: str | None = typer.Option(None, help="pin the services to these CPUs (taskset list, e.g. 0,1)"),
    retry: RetryPolicy = RetryPolicy(),
) -> None:
    """Reliability under faults, malformed input and load: the figures of RELIABILITY.md.

    Runs a fresh system on 127.0.0.1 (an embedded hub on a free port, its own namespace) with
    --restart on-failure, on validation seeds; every process it kills is one it started."""
    doc_path = out / "chaos.json"
    bad = [s for s in skip if s not in PHASES]
    if bad:
        raise typer.BadParameter(f"unknown phase {bad[0]!r}; choose from {', '.join(PHASES)}", param_hint="--skip")
    try:
        levels = [int(x) for x in load.split(",") if x.strip()]
        if not levels or min(levels) < 1 or max(levels) > 64:
            raise ValueError
    except ValueError:
        raise typer.BadParameter(f"{load!r}: comma-separated controller counts between 1 and 64, e.g. 1,2,4",
                                 param_hint="--load") from None
    runs = _parse_episodes(episode)
    if not (checkpoints / runs[0][0]).is_dir():
        raise typer.BadParameter(f"no checkpoint folder {checkpoints / runs[0][0]}", param_hint="--checkpoints")
    out.mkdir(parents=True, exist_ok=True)
    doc = json.loads(doc_path.read_text()) if doc_path.is_file() else {}
    prov = provenance()
    doc["meta"] = {"command": command_line(),
                   "json": str(doc_path), "out": str(out), **prov, "cpus": cpus or f"all {os.cpu_count()}",
                   "every_s": every, "seed": seed, "split": split_of(seed),
                   "episodes": ", ".join("/".join(r) for r in runs),
                   "load_condition": "/".join(runs[0])}

    def save() -> None:
        tmp = doc_path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(doc, indent=1, default=float))
        tmp.replace(doc_path)

    tasks = sorted({t for t, _, _ in runs})
    extra = {"policy": ["--checkpoints", str(checkpoints)], "detector": ["--checkpoints", str(checkpoints)],
             "matcher": ["--checkpoints", str(checkpoints), *[a for t in tasks for a in ("--preload", t)]]}
    restart = RestartPolicy(mode="on-failure", backoff_s=0.5, max_backoff_s=5.0, reset_after_s=5.0,
                            max_restarts=max(faults, 5), window_s=60.0)
    log_file = (out / "services.log").open("w")
    launcher = Launcher(namespace=f"chaos{uuid.uuid4().hex[:8]}", port=free_port(), specs=default_specs(matchers, extra),
                        cpus=cpus, restart=restart, sink=lambda name, line: print(f"{name} | {line}", file=log_file),
                        on_event=lambda m: console.print(f"[yellow]launcher[/] {m}", markup=True, highlight=False))
    try:
        with launcher:
            console.print(f"starting {len(launcher.specs)} services on {launcher.endpoint} "
                          f"(namespace {launcher.namespace}); logs: {out / 'services.log'}")
            launcher.wait_ready(300)
            if "fuzz" not in skip:
                doc["fuzz"] = _fuzz_phase(launcher, fuzz_per_key, seed)
                save()
            if "load" not in skip:
                doc["load"] = _load_phase(launcher, runs[0], levels, load_seconds, seed, retry)
                save()
            if "faults" not in skip:
                doc["faults"] = _fault_phase(launcher, runs, faults, every, max_minutes, seed, retry)
                save()
    except LaunchError as exc:
        console.print(f"[red]chaos: {exc}[/]")
        raise typer.Exit(1) from None
    finally:
        log_file.close()
    console.print(f"wrote {doc_path}; the report: aba lab report reliability --out {out}")


def _fuzz_phase(launcher: Launcher, per_key: int, seed: int) -> dict:
    from aba_lab.chaos.fuzz import fuzz
    from aba_lab.chaos.fuzz_keys import fuzz_targets

    console.print(f"[bold]fuzz[/]: {per_key:,} malformed messages per key")
    instances = [(s.service, s.instance_id) for s in launcher.specs]
    matchers = [i for s, i in instances if s == "matcher"]
    pids = {iid: p.pid for iid, p in launcher.procs.items()}
    session = open_session(client_config(launcher.endpoint))
    try:
        rep = fuzz(session, fuzz_targets(launcher.keys, matchers, instances), per_key, seed, pids)
    finally:
        session.close()
    return rep.to_json()


def _load_phase(launcher: Launcher, run: tuple[str, str, str], levels: list[int], seconds: float, seed: int,
                retry: RetryPolicy) -> list[dict]:
    from aba_lab.chaos.load import level_json, record_observations, run_load

    task, condition, method = run
    console.print(f"[bold]load[/]: {', '.join(map(str, levels))} controllers, {seconds:g} s each, on {task}/{condition}")
    histories = record_observations(launcher.endpoint, launcher.keys, task, condition, method, seed, retry)
    levels_out = run_load(launcher.endpoint, launcher.keys, task, method, histories, levels, seconds, retry)
    for x in levels_out:
        console.print(f"  {x.controllers} controllers: {x.chunks} chunks, p50 {x.latency_ms_p50} ms, "
                      f"p99 {x.latency_ms_p99} ms, {x.errors} errors")
    return level_json(levels_out)


def _fault_phase(launcher: Launcher, runs: list[tuple[str, str, str]], faults: int, every: float, max_minutes: float,
                 seed: int, retry: RetryPolicy) -> dict:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from aba_lab.chaos.faults import FaultRun, run_faults

    console.print(f"[bold]faults[/]: {faults} SIGKILLs, one every ~{every:g} s, at most {max_minutes:g} min")
    with Progress(TextColumn("faults"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.description}"),
                  TimeElapsedColumn(), console=console) as bar:
        job = bar.add_task("", total=faults)

        def progress(run: FaultRun) -> None:
            e = run.episodes[-1]
            bar.update(job, completed=len(run.faults), description=f"episodes {len(run.episodes)} (last: {e.ended}, "
                       f"{'success' if e.success else 'failure'}, lost {e.lost}, dup {e.duplicated})")

        run = run_faults(launcher, runs, faults, every, max_minutes * 60, seed + 1, retry, on_progress=progress,
                         injector_progress=lambda n: bar.update(job, completed=n))
    return run.to_json()
