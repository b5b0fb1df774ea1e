"""``aba bank``: the ID side of a checkpoint, built from the demonstrations it was trained on.

Its steps, in order (``--only`` picks some, ``--skip`` leaves some out): ``embeddings`` (the
embedding bank), ``plans`` (the plan bank), ``calibration`` (the OOD threshold), ``indexes`` (the
matcher's sim and cv mask indexes), ``profile`` (the proposal profile) and ``frames`` (the ID
frames a person sees: each row's front image and the camera's projection). The profile and the
frames describe the policy's own demonstrations, so they are refused for another dataset.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import typer

if TYPE_CHECKING:
    from aba_domain.replay_buffer import ReplayBuffer

DEFAULT_DATA = Path("data")
DEFAULT_RUNS = Path("runs") / "policy"


def check_task_name(task: str) -> None:
    if not task or "/" in task or task.startswith("."):
        raise typer.BadParameter(f"invalid task name {task!r}", param_hint="--task")


@dataclass(frozen=True)
class _Bank:
    """What the steps build from: the checkpoint, its task and the dataset."""

    task: str
    ckpt: Path
    data: Path
    max_profile_rows: int

    @property
    def dataset(self) -> Path:
        return self.data / f"{self.task}.zarr"


def _in_lerobot_env(b: _Bank, step: str) -> str | None:
    """A LeRobot checkpoint's policy steps run in LeRobot's environment (``python -m
    services.policy.bank_builder`` there); None for the project's own checkpoints."""
    from services.policy.checkpoint_info import CheckpointError, read_checkpoint_info

    try:
        if read_checkpoint_info(b.ckpt, task=b.task).backend != "lerobot":
            return None
    except CheckpointError as exc:
        raise typer.BadParameter(f"{b.ckpt}: not a usable checkpoint ({exc})", param_hint="--ckpt/--task") from None
    from services.policy.lerobot.environment import LeRobotEnvError, run_in_env

    try:
        run_in_env("services.policy.bank_builder", [step, str(b.ckpt), "--data", str(b.data), "--task", b.task])
    except LeRobotEnvError as exc:
        raise typer.BadParameter(str(exc), param_hint="--ckpt") from None
    return f"{step} (LeRobot's policy, in its environment): {b.ckpt}"


def _embeddings(b: _Bank) -> str:
    from aba_domain.replay_buffer import DatasetError
    from services.policy.bank_builder import build_bank
    from services.policy.checkpoint import CheckpointError

    if (done := _in_lerobot_env(b, "embeddings")) is not None:
        return done
    try:
        return f"embedding bank: {build_bank(b.ckpt, b.data, task=b.task)}"
    except CheckpointError as exc:
        raise typer.BadParameter(f"{b.ckpt}: not a usable checkpoint ({exc})", param_hint="--ckpt/--task") from None
    except DatasetError as exc:
        raise typer.BadParameter(str(exc), param_hint="--data") from None


def _plans(b: _Bank) -> str:
    from services.policy.bank_builder import build_plan_bank

    if (done := _in_lerobot_env(b, "plans")) is not None:
        return done
    return f"plan bank: {build_plan_bank(b.ckpt)}"


def _calibration(b: _Bank) -> str:
    from aba_domain.embedding_bank import load_bank
    from aba_domain.ood_calibration import CALIBRATION_FILE
    from services.detector.detector import calibrate_bank

    cal = calibrate_bank(load_bank(b.ckpt))
    return f"OOD calibration: {cal.save(b.ckpt / CALIBRATION_FILE)} (λ = {cal.threshold:.4f} at α = {cal.alpha})"


def _indexes(b: _Bank) -> str:
    from services.matcher.id_side import mask_index_path
    from services.matcher.index import build_index

    made = [f"{backend} mask index: {mask_index_path(b.ckpt, backend)} "
            f"({len(build_index(b.dataset, backend, out=mask_index_path(b.ckpt, backend)))} rows)"
            for backend in ("sim", "cv")]
    return "\n".join(made)


def _profile(b: _Bank) -> str:
    from services.expert.proposals import PROFILE_FILE, IdProfile, ProfileError

    try:
        made = IdProfile.from_dataset(b.dataset, max_rows=b.max_profile_rows)
    except (ProfileError, OSError, ValueError) as exc:
        raise typer.BadParameter(str(exc), param_hint="--data") from None
    counts = ", ".join(f"{lb} {sum(len(a) for a in cams.values())}" for lb, cams in made.stats.items())
    return f"proposal profile: {made.save(b.ckpt / PROFILE_FILE)} ({counts} object views)"


def _frames(b: _Bank) -> str:
    from rich.progress import track

    from aba_domain.id_frames import ID_FRAMES_FILE, WEBP_QUALITY, encode_frames, save_id_frames
    from aba_domain.replay_buffer import ReplayBuffer
    from services.sim.scene import front_projection

    buf = ReplayBuffer.open(b.dataset)
    images = buf.data["img_front"]
    chunk = 512
    rows = (img for lo in track(range(0, buf.n_steps, chunk), description="ID frames")
            for img in images[lo: lo + chunk])
    data, offsets = encode_frames(rows)
    size = int(images.shape[1])
    path = save_id_frames(b.ckpt / ID_FRAMES_FILE, data, offsets, front_projection(size),
                          {"rows": len(offsets) - 1, "image_size": size, "camera": "front", "webp_quality": WEBP_QUALITY,
                           "dataset_fingerprint": buf.load(("front",)).fingerprint()})
    return f"ID frames: {path} ({len(offsets) - 1} rows, {path.stat().st_size / 2**20:.1f} MiB)"


#: the steps of ``aba bank`` in order, and whether each describes the policy's own demonstrations
STEPS: dict[str, tuple[Callable[[_Bank], str], bool]] = {
    "embeddings": (_embeddings, False), "plans": (_plans, False), "calibration": (_calibration, False),
    "indexes": (_indexes, False), "profile": (_profile, True), "frames": (_frames, True),
}


#: how far a dataset's proprioception may be from the checkpoint's embedding bank's for the two
#: to be the same demonstrations (another MuJoCo build renders and steps a hair differently)
SAME_DEMOS_ATOL = 1e-2


def subset_of(buf: ReplayBuffer, training: Path) -> bool:
    """Whether every episode of ``buf`` (a loaded ReplayBuffer) is an episode of the training
    buffer at ``training``: the same condition and seed, the same states and actions (a smaller
    ID side for a policy trained on more demonstrations, e.g. ``aba collect --extend``)."""
    import numpy as np

    from aba_domain.replay_buffer import DatasetError, ReplayBuffer

    try:
        big = ReplayBuffer.open(training)
        where = {(e.get("condition"), e.get("seed")): i for i, e in enumerate(big.attrs.get("episodes", []))}
        if len(where) != big.n_episodes:
            return False  # its episodes are not told apart by condition and seed
        mine = buf.attrs.get("episodes", [])
        if len(mine) != buf.n_episodes or not mine:
            return False
        for i, e in enumerate(mine):
            j = where.get((e.get("condition"), e.get("seed")))
            if j is None:
                return False
            a, b_ = buf.episode_slice(i), big.episode_slice(j)
            if not (np.array_equal(buf.state[a], np.asarray(big.state[b_]))
                    and np.array_equal(buf.action[a], np.asarray(big.action[b_]))):
                return False
    except (DatasetError, OSError, KeyError, ValueError):
        return False
    return True


def _own_data(b: _Bank, trained_on: str, trained_path: str | None = None) -> None:
    """Refuse a dataset that is not the checkpoint's demonstrations (for the steps that describe
    them): its fingerprint is the training data's, its episodes are some of the training data's
    (:func:`subset_of`, when the training buffer is still at ``trained_path``), or its rows line
    up with the checkpoint's embedding bank (the same episodes and steps, the same proprioception
    within :data:`SAME_DEMOS_ATOL`: the same demonstrations collected again)."""
    import numpy as np

    from aba_domain.embedding_bank import BankError, load_bank
    from aba_domain.replay_buffer import DatasetError, ReplayBuffer

    try:
        buf = ReplayBuffer.open(b.dataset).load()
    except DatasetError as exc:
        raise typer.BadParameter(str(exc), param_hint="--data") from None
    got = buf.fingerprint()
    if got == trained_on:
        return
    if trained_path and Path(trained_path).resolve() != b.dataset.resolve() and subset_of(buf, Path(trained_path)):
        typer.echo(f"{b.dataset}: {buf.n_episodes} of the episodes the checkpoint was trained on ({trained_path})")
        return
    try:
        bank = load_bank(b.ckpt)
        episode, step = buf.episode_index()
        same = (len(bank) == buf.n_steps and np.array_equal(bank.episode, episode) and np.array_equal(bank.step, step)
                and float(np.abs(bank.proprio - buf.state).max()) <= SAME_DEMOS_ATOL)
    except (BankError, FileNotFoundError, OSError):
        same = False
    if same:
        typer.echo(f"{b.dataset}: the checkpoint's demonstrations collected again (fingerprint {got}, trained on "
                   f"{trained_on}): its rows line up with the embedding bank's")
        return
    raise typer.BadParameter(f"{b.dataset} (fingerprint {got}) is not the data {b.ckpt} was trained on "
                             f"(fingerprint {trained_on}); collect it again with the checkpoint's settings, "
                             "or skip the steps that describe it (--skip profile --skip frames)", param_hint="--data")


def bank(
    task: str = typer.Option(..., help="task name; must match the checkpoint"),
    ckpt: Path | None = typer.Option(None, help="checkpoint directory [default: runs/policy/<task>]"),
    data: Path = typer.Option(DEFAULT_DATA, help="directory holding <task>.zarr replay buffers"),
    only: list[str] | None = typer.Option(None, "--only", help=f"build only this step (repeatable): {', '.join(STEPS)}"),
    skip: list[str] | None = typer.Option(None, "--skip", help="leave this step out (repeatable)"),
    max_profile_rows: int = typer.Option(3000, min=100, max=100_000,
                                         help="demonstration frames sampled for the proposal profile"),
) -> None:
    """Build the ID side of a checkpoint: embedding bank, plan bank, OOD calibration, mask indexes,
    the expert gateway's proposal profile and the ID frames a person sees."""
    check_task_name(task)
    bad = sorted((set(only or []) | set(skip or [])) - set(STEPS))
    if bad:
        raise typer.BadParameter(f"unknown step(s) {bad}: choose from {', '.join(STEPS)}", param_hint="--only/--skip")
    b = _Bank(task, ckpt or DEFAULT_RUNS / task, data, max_profile_rows)
    try:
        meta = json.loads((b.ckpt / "config.json").read_text())
        trained, trained_on = meta["task"], meta["dataset_fingerprint"]
        trained_path = (meta.get("extra") or {}).get("dataset_path")
    except (OSError, ValueError, KeyError) as exc:
        raise typer.BadParameter(f"{b.ckpt}: not a checkpoint ({exc})", param_hint="--ckpt") from None
    if trained != task:
        raise typer.BadParameter(f"{b.ckpt} is a checkpoint of {trained!r}, not {task!r}", param_hint="--task")
    steps = [s for s in STEPS if (not only or s in only) and s not in (skip or [])]
    if any(STEPS[s][1] for s in steps):
        _own_data(b, trained_on, trained_path)
    for s in steps:
        typer.echo(STEPS[s][0](b))
