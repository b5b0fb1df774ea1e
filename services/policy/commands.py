"""CLI commands (plain typer-annotated functions, registered by the top-level CLI); ``aba train``,
which can judge checkpoints by validation rollouts, is the app's (:mod:`aba.app.cli_train`).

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


def check_task_name(task: str) -> None:
    if not task or "/" in task or task.startswith("."):
        raise typer.BadParameter(f"invalid task name {task!r}", param_hint="--task")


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

    check_task_name(task)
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
    backend: Annotated[
        str, typer.Option(help="torch, onnx (ONNX Runtime), openvino, both (torch and onnx) or all (the three); "
                               "several are interleaved in one run, their actions compared with the first's.")
    ] = "all",
    out: Annotated[Path | None, typer.Option(help="also write the JSON document here")] = None,
) -> None:
    """Time action-chunk inference (encode To observations + DDIM) on CPU; prints JSON."""
    from .bench import run_benchmark
    from .checkpoint import CheckpointError

    if iters <= 0:
        raise typer.BadParameter("must be positive", param_hint="--iters")
    if threads <= 0:
        raise typer.BadParameter("must be positive", param_hint="--threads")
    backends = {"torch": ("torch",), "onnx": ("onnx",), "openvino": ("openvino",), "both": ("torch", "onnx"),
                "all": ("torch", "onnx", "openvino")}.get(backend)
    if backends is None:
        raise typer.BadParameter("torch, onnx, openvino, both or all", param_hint="--backend")
    try:
        result = run_benchmark(ckpt, iters=iters, num_threads=threads, backends=backends)
    except CheckpointError as exc:
        raise typer.BadParameter(str(exc), param_hint="--ckpt") from exc
    text = json.dumps(result, indent=2)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text + "\n")
    typer.echo(text)
