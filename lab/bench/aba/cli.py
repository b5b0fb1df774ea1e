"""The typer command ``aba bench aba``: options, their checks, the JSON report on stdout (and ``--out``)."""

from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path

import typer

from aba_lab.bench.aba.common import BACKENDS, TASKS
from aba_lab.bench.aba.machine import BUSY_PATTERN, wait_until_quiet
from aba_lab.bench.aba.report import run_benchmark


def _check(task: list[str] | None, backend: list[str] | None, pool_task: str, pool_backend: list[str] | None,
           checkpoints: Path) -> None:
    """``typer.BadParameter`` (exit code 2) for an unknown task or backend or a missing checkpoint."""
    for b in [*(backend or []), *(pool_backend or [])]:
        if b not in BACKENDS:
            raise typer.BadParameter(f"unknown backend {b!r}; choose from {', '.join(BACKENDS)}")
    for t in [*(task or []), pool_task]:
        if t not in TASKS:
            raise typer.BadParameter(f"unknown task {t!r}; choose from {', '.join(TASKS)}")
    for t in task or TASKS:
        if not (checkpoints / t / "embedding_bank.npz").is_file():
            raise typer.BadParameter(f"{checkpoints / t}: no embedding_bank.npz", param_hint="--checkpoints")


def command(
    task: list[str] | None = typer.Option(None, "--task", help="task to benchmark (repeatable; default both)"),
    backend: list[str] | None = typer.Option(None, "--backend", help="matcher backend sim | cv (repeatable; default both)"),
    checkpoints: Path = typer.Option(Path("checkpoints"), help="shipped checkpoints, one folder per task"),
    detector_queries: int = typer.Option(2000, min=1, help="in-process detector calls timed per task"),
    detector_service_queries: int = typer.Option(300, min=1, help="detector round trips over Zenoh per task"),
    queries: int = typer.Option(100, min=1, help="in-process matcher queries per task and backend"),
    service_queries: int = typer.Option(60, min=1, help="matcher round trips over Zenoh per task and backend"),
    seeds: int = typer.Option(10, min=1, help="OOD episodes simulated per task for the query observations"),
    stride: int = typer.Option(4, min=1, help="one query observation every this many control steps"),
    pool_task: str = typer.Option("object-in-cup", help="task of the pool throughput query"),
    pool_backend: list[str] | None = typer.Option(None, "--pool-backend", help="pool query backend (repeatable; default both)"),
    pool_requests: int = typer.Option(600, min=1, help="requests per pool measurement"),
    pool_repeats: int = typer.Option(8, min=1, help="rounds of (1 worker, 2 workers) measurements, interleaved, "
                                                  "the order alternating"),
    pool_threads: int = typer.Option(4, min=1, max=64, help="client threads driving the pool"),
    no_services: bool = typer.Option(False, "--no-services", help="in-process only (no Zenoh, no pool)"),
    wait_quiet: float = typer.Option(0.0, min=0.0, help=f"minutes to wait (polling every 60 s) while `{BUSY_PATTERN}` jobs run"),
    out: Path | None = typer.Option(None, "--out", help="also write the JSON report here"),
    quiet: bool = typer.Option(False, "--quiet", help="no progress bar on stderr"),
) -> None:
    """Detector, matcher and matcher-pool latency / throughput of the ABA core on this machine (JSON)."""
    from aba_domain.catalog import CatalogError

    _check(task, backend, pool_task, pool_backend, checkpoints)
    err = (lambda s: None) if quiet else (lambda s: typer.echo(s, err=True))
    waited = wait_until_quiet(wait_quiet * 60, log=err) if wait_quiet > 0 else None
    try:
        rep = run_benchmark(tuple(task or TASKS), tuple(backend or BACKENDS), checkpoints,
                            detector_queries=detector_queries, detector_service_queries=detector_service_queries,
                            queries=queries, service_queries=service_queries, seeds=seeds, stride=stride,
                            pool_task=pool_task, pool_backends=tuple(pool_backend or BACKENDS),
                            pool_requests=pool_requests, pool_threads=pool_threads, pool_repeats=pool_repeats,
                            services=not no_services,
                            progress=not quiet, command_line=shlex.join(["aba", *sys.argv[1:]]), quiet=waited)
    except CatalogError as exc:
        raise typer.BadParameter(str(exc)) from None
    text = json.dumps(rep, indent=2)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text + "\n")
    typer.echo(text)
