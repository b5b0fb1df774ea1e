"""``aba train``: train the diffusion policy, optionally choosing the checkpoint by validation rollouts.

    aba train --task object-in-cup --steps 4000 --ckpt-every 500 --select-every 1000 --val-episodes 20

With ``--select-every N`` every N-th step's checkpoint is judged by ``--val-episodes`` Vanilla
rollouts per ID condition on validation seeds (:mod:`aba.app.selection`); the best is kept in
``<out>/best/``. Bad input exits with code 2 and a one-line message; an interrupt leaves a
resumable checkpoint, and a resumed run skips the candidates already judged.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from aba.domain.seeds import VALIDATION
from services.policy.commands import DEFAULT_DATA, DEFAULT_RUNS, check_task_name

from .selection import DEFAULT_SELECTION_SEED


def train(
    task: Annotated[str, typer.Option(help="Task name; the dataset is <data>/<task>.zarr.")],
    data: Annotated[Path, typer.Option(help="Directory holding <task>.zarr replay buffers.")] = DEFAULT_DATA,
    out: Annotated[
        Path | None, typer.Option(help="Checkpoint directory [default: runs/policy/<task>].")
    ] = None,
    steps: Annotated[int, typer.Option(help="Total optimizer steps (the lr schedule spans them).")] = 10_000,
    device: Annotated[str, typer.Option(help="torch device, e.g. cpu or cuda.")] = "cpu",
    seed: Annotated[int, typer.Option(help="Seed for init, batches and noise.")] = 0,
    resume: Annotated[bool, typer.Option(help="Continue from <out>/train_state.pt if present.")] = True,
    batch_size: Annotated[int | None, typer.Option(help="Override the config's batch size (64).")] = None,
    ckpt_every: Annotated[int, typer.Option(help="Steps between checkpoints.")] = 500,
    time_budget_min: Annotated[
        float | None, typer.Option(help="Stop (resumable) after this many minutes.")
    ] = None,
    threads: Annotated[int | None, typer.Option(help="torch threads [default: all cores].")] = None,
    select_every: Annotated[
        int | None,
        typer.Option(help="Judge every N-th step's checkpoint (a multiple of --ckpt-every) and the last by "
                          "validation rollouts; the best goes to <out>/best/."),
    ] = None,
    val_episodes: Annotated[int, typer.Option(help="Vanilla rollouts per ID condition per judged checkpoint.")] = 20,
    val_seed: Annotated[
        int, typer.Option(help=f"First seed of the judging rollouts (the {VALIDATION} split).")
    ] = DEFAULT_SELECTION_SEED,
    val_workers: Annotated[int, typer.Option(help="Parallel rollout workers while judging.")] = 2,
) -> None:
    """Train the diffusion policy for TASK; writes model.safetensors, config.json, train_state.pt."""
    from aba.domain.replay_buffer import DatasetError
    from services.policy.checkpoint import CheckpointError
    from services.policy.train import train as run_train

    check_task_name(task)
    for name, value in (
        ("--steps", steps),
        ("--ckpt-every", ckpt_every),
        ("--batch-size", batch_size or 1),
        ("--threads", threads or 1),
        ("--select-every", select_every or 1),
        ("--val-episodes", val_episodes),
        ("--val-workers", val_workers),
    ):
        if value <= 0:
            raise typer.BadParameter(f"must be positive, got {value}", param_hint=name)
    if time_budget_min is not None and time_budget_min <= 0:
        raise typer.BadParameter("must be positive", param_hint="--time-budget-min")
    if select_every is not None and select_every % ckpt_every:
        raise typer.BadParameter(f"{select_every} is not a multiple of --ckpt-every {ckpt_every}",
                                 param_hint="--select-every")
    out = out or DEFAULT_RUNS / task
    hook = None
    if select_every is not None:
        from .selection import ValidationSelector

        try:
            hook = ValidationSelector(task, out, steps, select_every, val_episodes, seed=val_seed, workers=val_workers)
        except ValueError as exc:
            raise typer.BadParameter(str(exc), param_hint="--val-seed/--task") from None
    try:
        path = run_train(
            task, data, out, steps, device=device, seed=seed, batch_size=batch_size, resume=resume,
            ckpt_every=ckpt_every, time_budget_s=None if time_budget_min is None else 60.0 * time_budget_min,
            num_threads=threads, on_checkpoint=hook,
        )  # fmt: skip
    except DatasetError as exc:
        raise typer.BadParameter(str(exc), param_hint="--data/--task") from exc
    except CheckpointError as exc:
        raise typer.BadParameter(f"{exc} (use --no-resume to start afresh)", param_hint="--out") from exc
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    typer.echo(f"checkpoint: {path}")
    if hook is not None:
        best = hook.best()
        if best is not None:
            typer.echo(f"best by validation rollouts: step {best.step} ({best.total}/{best.of}) in {out / 'best'}")
