"""``aba bank``: the ID side of a checkpoint, built from the demonstrations it was trained on."""

from __future__ import annotations

import json
from pathlib import Path

import typer

DEFAULT_DATA = Path("data")
DEFAULT_RUNS = Path("runs") / "policy"


def check_task_name(task: str) -> None:
    if not task or "/" in task or task.startswith("."):
        raise typer.BadParameter(f"invalid task name {task!r}", param_hint="--task")


def bank(
    task: str = typer.Option(..., help="task name; must match the checkpoint"),
    ckpt: Path | None = typer.Option(None, help="checkpoint directory [default: runs/policy/<task>]"),
    data: Path = typer.Option(DEFAULT_DATA, help="directory holding <task>.zarr replay buffers"),
    indexes: bool = typer.Option(True, help="also build the matcher's sim and cv mask indexes (the dataset's "
                                 "segmentation)"),
    profile: bool = typer.Option(True, help="also build the proposal profile (the dataset's segmentation)"),
    max_profile_rows: int = typer.Option(3000, min=100, max=100_000,
                                         help="demonstration frames sampled for the proposal profile"),
) -> None:
    """Build the ID side of a checkpoint: embedding bank, plan bank, OOD calibration, mask indexes
    and the expert gateway's proposal profile (shape and colour of each ID object)."""
    from aba_domain.embedding_bank import load_bank
    from aba_domain.ood_calibration import CALIBRATION_FILE
    from aba_domain.replay_buffer import DatasetError, ReplayBuffer
    from services.detector.detector import calibrate_bank
    from services.expert.proposals import PROFILE_FILE, IdProfile, ProfileError
    from services.matcher.id_side import mask_index_path
    from services.matcher.index import build_index
    from services.policy.bank_builder import build_bank, build_plan_bank
    from services.policy.checkpoint import CheckpointError

    check_task_name(task)
    ckpt = ckpt or DEFAULT_RUNS / task
    dataset = data / f"{task}.zarr"
    try:
        meta = json.loads((ckpt / "config.json").read_text())
        trained, trained_on = meta["task"], meta["dataset_fingerprint"]
    except (OSError, ValueError, KeyError) as exc:
        raise typer.BadParameter(f"{ckpt}: not a checkpoint ({exc})", param_hint="--ckpt") from None
    if trained != task:
        raise typer.BadParameter(f"{ckpt} is a checkpoint of {trained!r}, not {task!r}", param_hint="--task")
    if profile:  # the proposal profile describes the ID objects the policy saw: its own data only
        try:
            got = ReplayBuffer.open(dataset).load().fingerprint()
        except DatasetError as exc:
            raise typer.BadParameter(str(exc), param_hint="--data") from None
        if got != trained_on:
            raise typer.BadParameter(f"{dataset} (fingerprint {got}) is not the data {ckpt} was trained on "
                                     f"(fingerprint {trained_on}); collect it again with the checkpoint's settings, "
                                     "or build without --profile", param_hint="--data")
    try:
        typer.echo(f"embedding bank: {build_bank(ckpt, data, task=task)}")
    except CheckpointError as exc:
        raise typer.BadParameter(f"{ckpt}: not a usable checkpoint ({exc})", param_hint="--ckpt/--task") from None
    except DatasetError as exc:
        raise typer.BadParameter(str(exc), param_hint="--data") from None
    typer.echo(f"plan bank: {build_plan_bank(ckpt)}")
    cal = calibrate_bank(load_bank(ckpt))
    typer.echo(f"OOD calibration: {cal.save(ckpt / CALIBRATION_FILE)} (λ = {cal.threshold:.4f} at α = {cal.alpha})")
    if indexes:
        for backend in ("sim", "cv"):
            ix = build_index(dataset, backend, out=mask_index_path(ckpt, backend))
            typer.echo(f"{backend} mask index: {mask_index_path(ckpt, backend)} ({len(ix)} rows)")
    if not profile:
        return
    try:
        made = IdProfile.from_dataset(dataset, max_rows=max_profile_rows)
    except (ProfileError, OSError, ValueError) as exc:
        raise typer.BadParameter(str(exc), param_hint="--data") from None
    counts = ", ".join(f"{lb} {sum(len(a) for a in cams.values())}" for lb, cams in made.stats.items())
    typer.echo(f"proposal profile: {made.save(ckpt / PROFILE_FILE)} ({counts} object views)")
