"""``aba lerobot``: the demonstrations as a LeRobotDataset and back, and LeRobot's diffusion
policy trained by LeRobot's own trainer. Each command runs ``python -m services.policy.lerobot``
in LeRobot's environment (``make lerobot-env``; :mod:`services.policy.lerobot.environment`)."""

from __future__ import annotations

from pathlib import Path

import typer

from aba.cli.data import DEFAULT_DATA, check_task_name

app = typer.Typer(help="ABA around LeRobot: its dataset format and its diffusion policy (runs in LeRobot's "
                       "environment: make lerobot-env)", no_args_is_help=True)
DEFAULT_DATASETS = Path("runs") / "lerobot" / "datasets"


def _run(args: list[str]) -> None:
    from services.policy.lerobot.environment import LeRobotEnvError, run_in_env

    try:
        code = run_in_env("services.policy.lerobot", args, check=False)
    except LeRobotEnvError as exc:
        raise typer.BadParameter(str(exc)) from None
    if code != 0:
        raise typer.Exit(code)


@app.command("export")
def export(
    task: str = typer.Option(..., help="the task whose replay buffer to export"),
    data: Path = typer.Option(DEFAULT_DATA, help="directory holding <task>.zarr"),
    out: Path | None = typer.Option(None, help=f"the dataset's folder [default: {DEFAULT_DATASETS}/<task>]"),
    episodes: int | None = typer.Option(None, min=1, help="only the first N episodes"),
    overwrite: bool = typer.Option(False, help="replace an existing dataset folder"),
) -> None:
    """The replay buffer as a LeRobotDataset (v3.0), by LeRobot's writer: images as AV1 video,
    state, action, the task text, and ABA's masks and episode attributes as extras."""
    check_task_name(task)
    args = ["export", str(data / f"{task}.zarr"), str(out or DEFAULT_DATASETS / task)]
    args += ["--episodes", str(episodes)] if episodes else []
    _run(args + (["--overwrite"] if overwrite else []))


@app.command("import")
def import_(
    dataset: Path = typer.Argument(..., help="a LeRobotDataset folder"),
    out: Path = typer.Option(..., help="the replay buffer to write, <data>/<task>.zarr"),
) -> None:
    """A LeRobotDataset as the project's replay buffer, by LeRobot's loader (images decoded
    from its videos; state, action, masks and attributes exactly)."""
    _run(["import", str(dataset), str(out)])


@app.command("train")
def train(
    task: str = typer.Option(..., help="the task"),
    dataset: Path | None = typer.Option(None, help=f"the LeRobotDataset [default: {DEFAULT_DATASETS}/<task>]"),
    steps: int = typer.Option(2000, min=1, help="train up to this step (a run goes on from its last checkpoint)"),
    batch_size: int = typer.Option(32, min=1),
    save_freq: int = typer.Option(250, min=1, help="steps between LeRobot's checkpoints (the resume points)"),
    run: Path | None = typer.Option(None, help="LeRobot's output folder [default: runs/lerobot/train/<task>]"),
    ckpt: Path | None = typer.Option(None, help="the ABA checkpoint to write [default: checkpoints/lerobot/<task>]"),
    package_only: bool = typer.Option(False, help="only write the checkpoint from the run's last save"),
) -> None:
    """LeRobot's DiffusionPolicy by LeRobot's trainer (lerobot-train, CPU recipe:
    services/policy/lerobot/training.py), resumable; then the ABA checkpoint folder around it.
    Build its ID side next: aba bank --task TASK --ckpt checkpoints/lerobot/TASK."""
    check_task_name(task)
    args = ["train", str(dataset or DEFAULT_DATASETS / task), "--task", task,
            "--run", str(run or Path("runs") / "lerobot" / "train" / task),
            "--ckpt", str(ckpt or Path("checkpoints") / "lerobot" / task), "--steps", str(steps),
            "--batch-size", str(batch_size), "--save-freq", str(save_freq)]
    _run(args + (["--package-only"] if package_only else []))
