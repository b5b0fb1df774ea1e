"""``aba train``: train the diffusion policy; ``--keep-every N`` keeps a copy of every N-th step's
checkpoint (and the last) as a candidate, ``<out>/candidates/step-NNNNNN/<task>/``, for the lab to
judge by validation rollouts (``aba lab select``).

    aba train --task object-in-cup --steps 4000 --ckpt-every 500 --keep-every 1000

Bad input exits with code 2 and a one-line message; an interrupt leaves a resumable checkpoint.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Annotated

import typer

from aba.cli.data import DEFAULT_DATA, DEFAULT_RUNS, check_task_name

CANDIDATES_DIR = "candidates"
CHECKPOINT_FILES = ("model.safetensors", "config.json")


def candidate_dir(out: Path, step: int) -> Path:
    return out / CANDIDATES_DIR / f"step-{step:06d}"


class CandidateKeeper:
    """The training hook that copies every ``every``-th step's checkpoint (and the last) into
    :func:`candidate_dir` as ``<task>/model.safetensors`` and ``config.json``."""

    def __init__(self, task: str, out: Path, total_steps: int, every: int) -> None:
        self.task, self.out, self.total_steps, self.every = task, out, total_steps, every

    def __call__(self, ckpt_dir: Path, step: int) -> None:
        if step <= 0 or (step % self.every and step < self.total_steps):
            return
        dest = candidate_dir(self.out, step) / self.task
        dest.mkdir(parents=True, exist_ok=True)
        for name in CHECKPOINT_FILES:
            shutil.copy2(Path(ckpt_dir) / name, dest / name)


def parse_weights(items: list[str]) -> dict[str, float]:
    """``["pen=2", …]`` → ``{"pen": 2.0}``; a malformed item is a ``typer.BadParameter``."""
    out: dict[str, float] = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            w = float(value)
        except ValueError:
            w = float("nan")
        if not sep or not name.strip() or not (w > 0 and w < float("inf")) or name.strip() in out:
            raise typer.BadParameter(f"{item!r}: expected CONDITION=W, W a positive number, each condition once",
                                     param_hint="--weight")
        out[name.strip()] = w
    return out


def train(
    task: Annotated[str, typer.Option(help="Task name; the dataset is <data>/<task>.zarr.")],
    data: Annotated[Path, typer.Option(help="Directory holding <task>.zarr replay buffers.")] = DEFAULT_DATA,
    out: Annotated[Path | None, typer.Option(help="Checkpoint directory [default: runs/policy/<task>].")] = None,
    steps: Annotated[int, typer.Option(min=1, help="Total optimizer steps (the lr schedule spans them).")] = 10_000,
    device: Annotated[str, typer.Option(help="torch device, e.g. cpu or cuda.")] = "cpu",
    seed: Annotated[int, typer.Option(help="Seed for init, batches and noise.")] = 0,
    resume: Annotated[bool, typer.Option(help="Continue from <out>/train_state.pt if present.")] = True,
    batch_size: Annotated[int | None, typer.Option(min=1, help="Override the config's batch size (64).")] = None,
    ckpt_every: Annotated[int, typer.Option(min=1, help="Steps between checkpoints.")] = 500,
    keep_every: Annotated[int | None, typer.Option(min=1, help="Keep every N-th step's checkpoint (a multiple of "
                                                   "--ckpt-every) and the last as candidates in <out>/candidates/.")] = None,
    time_budget_min: Annotated[float | None, typer.Option(help="Stop (resumable) after this many minutes.")] = None,
    threads: Annotated[int | None, typer.Option(min=1, help="torch threads [default: all cores].")] = None,
    weight: Annotated[list[str] | None, typer.Option(help="CONDITION=W: sample that condition's episodes W times "
                                                     "as often (repeatable; e.g. pen=2 for a pen-heavy mix).")] = None,
    crop: Annotated[int | None, typer.Option(min=16, help="Square crop of the images fed to the encoder, in px "
                                             "(random in training, centred at inference) [default: 7/8 of the image].")] = None,
) -> None:
    """Train the diffusion policy for TASK; writes model.safetensors, config.json, train_state.pt."""
    from aba_domain.replay_buffer import DatasetError
    from services.policy.checkpoint import CheckpointError
    from services.policy.train import train as run_train

    check_task_name(task)
    if time_budget_min is not None and time_budget_min <= 0:
        raise typer.BadParameter("must be positive", param_hint="--time-budget-min")
    if keep_every is not None and keep_every % ckpt_every:
        raise typer.BadParameter(f"{keep_every} is not a multiple of --ckpt-every {ckpt_every}",
                                 param_hint="--keep-every")
    weights = parse_weights(weight or [])
    overrides = {} if crop is None else {"crop_size": crop}
    out = out or DEFAULT_RUNS / task
    hook = CandidateKeeper(task, out, steps, keep_every) if keep_every is not None else None
    try:
        path = run_train(
            task, data, out, steps, device=device, seed=seed, batch_size=batch_size, resume=resume,
            ckpt_every=ckpt_every, time_budget_s=None if time_budget_min is None else 60.0 * time_budget_min,
            num_threads=threads, on_checkpoint=hook, condition_weights=weights, overrides=overrides,
        )  # fmt: skip
    except DatasetError as exc:
        raise typer.BadParameter(str(exc), param_hint="--data/--task") from exc
    except CheckpointError as exc:
        raise typer.BadParameter(f"{exc} (use --no-resume to start afresh)", param_hint="--out") from exc
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    typer.echo(f"checkpoint: {path}" + (f"; candidates in {out / CANDIDATES_DIR}" if hook is not None else ""))
