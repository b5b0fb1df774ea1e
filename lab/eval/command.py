"""``aba lab eval``: the paper's protocol, every condition × method × N rollouts through the real
services, resumable (:mod:`aba_lab.eval.protocol`); ``--expert-memory``: the expert memory's
evaluation (:mod:`aba_lab.eval.memory`). The report is written by ``aba lab report``."""

from __future__ import annotations

import signal
import time
from pathlib import Path
from typing import Any

import typer
from rich.console import Console

from aba.cli.options import with_settings
from aba.loop.episode import AbaConfig
from aba.system import InputError, check_inputs, policy_backend
from aba_domain import methods
from aba_domain.catalog import TASKS, load_catalog
from aba_lab.eval.protocol import RECORDED_LOOP_SETTINGS, TEST_LEDGER, EvalSettings, plan_jobs, run_eval
from aba_runtime.clients import ServiceError
from aba_runtime.launcher import LaunchError
from aba_runtime.transport import TransportError

console = Console(highlight=False)
METHOD_HELP = ", ".join(methods.NAMES)


def _check_eval_inputs(tasks: list[str], conditions: list[str] | None, names: list[str], catalog: list[Path],
                       expert_file: list[Path]) -> None:
    try:
        for name in names:
            methods.get(name)
        for t in tasks:
            check_inputs(t, [], [], catalog, expert_file)
        known = {c.name for t in tasks for c in load_catalog(catalog).conditions_for(t)}
        unknown = [c for c in (conditions or []) if c not in known]
        if unknown:
            raise InputError(f"unknown condition(s) {unknown} for {tasks}; valid: {', '.join(sorted(known))}")
    except (InputError, ValueError) as exc:
        raise typer.BadParameter(str(exc)) from None


def _memory_eval(tasks: list[str], conditions: list[str] | None, out: Path, settings: EvalSettings,
                 checkpoints: Path, catalog: list[Path], expert_file: list[Path], policy_python: str | None) -> None:
    """``aba lab eval --expert-memory`` (:mod:`aba_lab.eval.memory`)."""
    from aba_lab.eval import memory as memory_eval
    from aba_lab.eval.protocol import log_invocation

    if settings.split != "validation":
        raise typer.BadParameter("--expert-memory runs on validation seeds only", param_hint="--split")
    try:
        sequences = memory_eval.plan(tasks, conditions, settings.episodes, settings.first_seed, catalog)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None
    t0, failed, records = time.monotonic(), None, []
    try:
        records = memory_eval.run(sequences, out, checkpoints, catalog, expert_file, console=console,
                                  policy_python=policy_python)
    except (RuntimeError, LaunchError, TransportError, ServiceError) as exc:
        failed = str(exc)
        console.print(f"[red]error:[/] {exc}", markup=False)
        raise typer.Exit(1) from None
    finally:
        log_invocation(out, t0, 0 if failed else len(records), 1, None, failed)
    console.print(f"{len(records)} episodes in {out / 'records.jsonl'}; the summary: aba lab report memory --out {out}")


@with_settings(EvalSettings, param="settings")
@with_settings(AbaConfig, only=RECORDED_LOOP_SETTINGS)
def evaluate(
    tasks: list[str] | None = typer.Option(None, "--tasks", help="task(s) [default: both]"),
    conditions: list[str] | None = typer.Option(None, "--conditions", help="condition(s) [default: all of each task]"),
    method_names: list[str] | None = typer.Option(None, "--methods", help=f"{METHOD_HELP} [default: all]"),
    out: Path = typer.Option(Path("runs") / "eval", help="folder of records.jsonl and the services' logs"),
    checkpoints: Path | None = typer.Option(None, help="checkpoints (one folder per task) [default: the policy "
                                            "backend's, checkpoints/ or checkpoints/lerobot/]"),
    catalog: list[Path] | None = typer.Option(None, "--catalog", help="extra catalogue file (TOML/YAML), repeatable"),
    expert_file: list[Path] | None = typer.Option(None, "--expert-file", help="extra oracle correspondence file"),
    ledger: Path = typer.Option(TEST_LEDGER, help="the test-split ledger: each test seed once per checkpoint"),
    expert_memory: bool = typer.Option(False, "--expert-memory", help="instead: ABA over sequences of --episodes "
                                       "consecutive episodes per condition (default: every OOD condition), with and "
                                       "without the gateway's correspondence memory, the oracle confirming "
                                       "proposals; writes its records to --out (validation seeds only)"),
    settings: EvalSettings = EvalSettings(),
    config: AbaConfig = AbaConfig(),
) -> None:
    """The paper's protocol: every condition × method × N rollouts through the real services, into
    <out>/records.jsonl; resumable. The report: aba lab report results --out OUT."""
    tasks = tasks or list(TASKS)
    names = method_names or list(methods.NAMES)
    _check_eval_inputs(tasks, conditions, names, catalog or [], expert_file or [])
    try:
        checkpoints, policy_python = policy_backend(settings.policy_backend, checkpoints)
    except InputError as exc:
        raise typer.BadParameter(str(exc), param_hint="--policy-backend") from None
    if expert_memory:
        _memory_eval(tasks, conditions, out, settings, checkpoints, catalog or [], expert_file or [], policy_python)
        return
    jobs = plan_jobs(tasks, conditions, names, settings.episodes, settings.first_seed, catalog or [])

    def _interrupt(*_: object) -> None:
        raise KeyboardInterrupt  # SIGTERM stops the evaluation like Ctrl-C: workers ended, records kept

    signal.signal(signal.SIGTERM, _interrupt)
    loop: dict[str, Any] = {k: getattr(config, k) for k in RECORDED_LOOP_SETTINGS}
    try:
        records = run_eval(jobs, out, settings, checkpoints, catalog or [], expert_file or [], console=console,
                           loop=loop, ledger=ledger)
    except RuntimeError as exc:
        console.print(f"[red]{exc}[/]")
        raise typer.Exit(1) from None
    console.print(f"{len(records)} rollouts in {out / 'records.jsonl'}; the report: aba lab report results --out {out}")
