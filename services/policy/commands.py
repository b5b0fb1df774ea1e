"""CLI commands (plain typer-annotated functions, registered by the top-level CLI).

Bad input (missing dataset or key, bad checkpoint, invalid values) exits with code 2 and a
one-line message; a keyboard interrupt during training leaves a resumable checkpoint.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

DEFAULT_DATA = Path("data")
DEFAULT_RUNS = Path("runs") / "policy"


def _default_ckpt(task: str) -> Path:
    return DEFAULT_RUNS / task


def _check_task(task: str) -> None:
    if not task or "/" in task or task.startswith("."):
        raise typer.BadParameter(f"invalid task name {task!r}", param_hint="--task")


def train(
    task: Annotated[str, typer.Option(help="Task name; the dataset is <data>/<task>.zarr.")],
    data: Annotated[Path, typer.Option(help="Directory holding <task>.zarr replay buffers.")] = DEFAULT_DATA,
    out: Annotated[
        Path | None, typer.Option(help="Checkpoint directory [default: runs/policy/<task>].")
    ] = None,
    steps: Annotated[int, typer.Option(help="Total optimizer steps.")] = 10_000,
    device: Annotated[str, typer.Option(help="torch device, e.g. cpu or cuda.")] = "cpu",
    seed: Annotated[int, typer.Option(help="Seed for init, batches and noise.")] = 0,
    resume: Annotated[bool, typer.Option(help="Continue from <out>/train_state.pt if present.")] = True,
    batch_size: Annotated[int | None, typer.Option(help="Override the config's batch size (64).")] = None,
    ckpt_every: Annotated[int, typer.Option(help="Steps between checkpoints.")] = 500,
    time_budget_min: Annotated[
        float | None, typer.Option(help="Stop (resumable) after this many minutes.")
    ] = None,
    threads: Annotated[int | None, typer.Option(help="torch threads [default: all cores].")] = None,
) -> None:
    """Train the diffusion policy for TASK; writes model.safetensors, config.json, train_state.pt."""
    from aba.domain.replay_buffer import DatasetError

    from .checkpoint import CheckpointError
    from .train import train as run_train

    _check_task(task)
    for name, value in (
        ("--steps", steps),
        ("--ckpt-every", ckpt_every),
        ("--batch-size", batch_size or 1),
        ("--threads", threads or 1),
    ):
        if value <= 0:
            raise typer.BadParameter(f"must be positive, got {value}", param_hint=name)
    if time_budget_min is not None and time_budget_min <= 0:
        raise typer.BadParameter("must be positive", param_hint="--time-budget-min")
    out = out or _default_ckpt(task)
    try:
        path = run_train(
            task, data, out, steps, device=device, seed=seed, batch_size=batch_size, resume=resume,
            ckpt_every=ckpt_every, time_budget_s=None if time_budget_min is None else 60.0 * time_budget_min,
            num_threads=threads,
        )  # fmt: skip
    except DatasetError as exc:
        raise typer.BadParameter(str(exc), param_hint="--data/--task") from exc
    except CheckpointError as exc:
        raise typer.BadParameter(f"{exc} (use --no-resume to start afresh)", param_hint="--out") from exc
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    typer.echo(f"checkpoint: {path}")


def bank(
    task: Annotated[str, typer.Option(help="Task name; must match the checkpoint.")],
    ckpt: Annotated[
        Path | None, typer.Option(help="Checkpoint directory [default: runs/policy/<task>].")
    ] = None,
    data: Annotated[Path, typer.Option(help="Directory holding <task>.zarr replay buffers.")] = DEFAULT_DATA,
) -> None:
    """Embed every observation of <data>/<task>.zarr into <ckpt>/embedding_bank.npz."""
    from aba.domain.replay_buffer import DatasetError

    from .bank_builder import build_bank
    from .checkpoint import CheckpointError

    _check_task(task)
    try:
        path = build_bank(ckpt or _default_ckpt(task), data, task=task)
    except CheckpointError as exc:
        raise typer.BadParameter(str(exc), param_hint="--ckpt/--task") from exc
    except DatasetError as exc:
        raise typer.BadParameter(str(exc), param_hint="--data") from exc
    typer.echo(f"embedding bank: {path}")


def bench(
    ckpt: Annotated[
        Path | None, typer.Option(help="Checkpoint directory (random weights if omitted).")
    ] = None,
    iters: Annotated[int, typer.Option(help="Timed action chunks.")] = 100,
    threads: Annotated[
        int, typer.Option(help="torch threads (default 1, as the policy service uses).")
    ] = 1,
) -> None:
    """Time action-chunk inference (encode To observations + DDIM) on CPU; prints JSON."""
    from .bench import run_benchmark
    from .checkpoint import CheckpointError

    if iters <= 0:
        raise typer.BadParameter("must be positive", param_hint="--iters")
    if threads <= 0:
        raise typer.BadParameter("must be positive", param_hint="--threads")
    try:
        result = run_benchmark(ckpt, iters=iters, num_threads=threads)
    except CheckpointError as exc:
        raise typer.BadParameter(str(exc), param_hint="--ckpt") from exc
    typer.echo(json.dumps(result, indent=2))
