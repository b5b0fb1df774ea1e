"""Training loop: seeded, resumable, periodic checkpoints, rich progress bar, loss-curve PNG.

Recipe (diffusion_policy's, scaled down for CPU): AdamW, linear warm-up then cosine decay of the
learning rate to 0 over ``steps``, global grad-norm clipping, EMA with power-0.75 warm-up; the
EMA weights are what ``model.safetensors`` holds. Batches are drawn uniformly with replacement
from a seeded ``torch.Generator`` whose state is checkpointed, so an interrupted run resumes
exactly where it stopped.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from aba_domain.replay_buffer import DatasetError, ReplayBuffer, dataset_path

from . import cpu_count
from .checkpoint import (
    TRAIN_STATE_FILE,
    CheckpointError,
    load_train_state,
    save_checkpoint,
    save_train_state,
)
from .config import PolicyConfig, default_crop
from .dataset import SequenceDataset
from .ema import EMA
from .model import DiffusionPolicy

log = logging.getLogger(__name__)
LOSS_PLOT_FILE = "loss_curve.png"
#: called as ``on_checkpoint(out_dir, step)`` after every checkpoint written (periodic and final)
CheckpointHook = Callable[[Path, int], None]


def _warn_if_busy() -> None:
    """Log the threading setup; warn when other processes already load the cores."""
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0
    policy = os.environ.get("OMP_WAIT_POLICY", "unset")
    log.info("torch threads %d, OMP_WAIT_POLICY=%s, load average %.2f", torch.get_num_threads(), policy, load)
    if policy.upper() != "PASSIVE" and load > 0.5:
        log.warning(
            "OMP_WAIT_POLICY is not PASSIVE and the machine is busy: multi-threaded steps may be many "
            "times slower; set OMP_WAIT_POLICY=PASSIVE before torch is imported"
        )


def lr_factor(step: int, total: int, warmup: int) -> float:
    """Multiplier of the base lr at optimizer step ``step``: linear warm-up, cosine decay to 0."""
    if warmup > 0 and step < warmup:
        return (step + 1) / warmup
    span = max(1, total - warmup)
    progress = min(1.0, (step - warmup) / span)
    return 0.5 * (1.0 + math.cos(math.pi * progress))


def config_for_data(data: ReplayBuffer, batch_size: int | None = None, **overrides: Any) -> PolicyConfig:
    """Default config adapted to a dataset's image size and cameras."""
    size = data.image_size
    kwargs: dict[str, Any] = {"image_size": size, "crop_size": default_crop(size), "cameras": data.cameras}
    if batch_size is not None:
        kwargs["batch_size"] = batch_size
    kwargs.update(overrides)
    return PolicyConfig(**kwargs)


def plot_losses(losses: np.ndarray, path: Path, title: str = "") -> None:
    """Loss per step (faint) and its moving average, log-scale, to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    steps = np.arange(1, len(losses) + 1)
    ax.plot(steps, losses, alpha=0.25, lw=0.8, label="loss")
    if len(losses) >= 2:
        w = max(1, min(200, len(losses) // 10))
        smooth = np.convolve(losses, np.ones(w) / w, mode="valid")
        ax.plot(steps[w - 1 :], smooth, lw=1.5, label=f"moving average ({w})")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("denoising MSE")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


class _Trainer:
    """State of one training run (model, EMA, optimizer, RNG, losses) and its persistence."""

    def __init__(self, task: str, data: ReplayBuffer, config: PolicyConfig, device: torch.device, seed: int,
                 condition_weights: dict[str, float] | None = None):
        self.task, self.data, self.config, self.device = task, data, config, device
        self.fingerprint = data.fingerprint()
        self.condition_weights = dict(sorted((condition_weights or {}).items()))
        self.dataset = SequenceDataset(data, config, self.condition_weights)
        torch.manual_seed(seed)
        self.model = DiffusionPolicy(config)
        self.model.proprio_normalizer.fit(data.state)
        self.model.action_normalizer.fit(data.action)
        self.model.to(device).train()
        self.ema = EMA(self.model, config.ema_power, config.ema_inv_gamma, config.ema_max_decay)
        self.optimizer = torch.optim.AdamW(
            self.model.parameters(), lr=config.lr, betas=config.betas, weight_decay=config.weight_decay
        )
        self.generator = torch.Generator().manual_seed(seed + 1)
        self.step = 0
        self.losses: list[float] = []
        self.elapsed_s = 0.0

    def state_dict(self) -> dict[str, Any]:
        return {
            "step": self.step,
            "task": self.task,
            "policy_config": self.config.to_dict(),
            "dataset_fingerprint": self.fingerprint,
            "condition_weights": self.condition_weights,
            "model": self.model.state_dict(),
            "ema": self.ema.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "generator": self.generator.get_state(),
            "torch_rng": torch.get_rng_state(),
            "losses": torch.tensor(self.losses, dtype=torch.float32),
            "elapsed_s": self.elapsed_s,
        }

    def load_state_dict(self, state: dict[str, Any], path: Path) -> None:
        if state["task"] != self.task:
            raise CheckpointError(f"{path}: training state is for task {state['task']!r}, not {self.task!r}")
        if state["policy_config"] != self.config.to_dict():
            raise CheckpointError(f"{path}: training state was made with a different PolicyConfig")
        if state.get("dataset_fingerprint") != self.fingerprint:
            raise CheckpointError(
                f"{path}: training state was made on another dataset "
                f"(fingerprint {state.get('dataset_fingerprint')} != {self.fingerprint})"
            )
        saved_weights = dict(state.get("condition_weights") or {})
        if saved_weights != self.condition_weights:
            raise CheckpointError(
                f"{path}: training state was made with condition weights {saved_weights or 'none'}, "
                f"not {self.condition_weights or 'none'}"
            )
        self.model.load_state_dict(state["model"])
        self.ema.load_state_dict(state["ema"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])
        self.step = int(state["step"])
        self.losses = [float(x) for x in state["losses"]]
        self.elapsed_s = float(state.get("elapsed_s", 0.0))

    def train_step(self, total_steps: int) -> float:
        c = self.config
        lr = c.lr * lr_factor(self.step, total_steps, c.warmup_steps)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        batch = self.dataset.sample(c.batch_size, self.generator)
        loss = self.model.compute_loss(batch, generator=self.generator)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if c.grad_clip_norm > 0:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), c.grad_clip_norm)
        self.optimizer.step()
        self.ema.update(self.model)
        self.step += 1
        value = float(loss.detach())
        self.losses.append(value)
        return value

    def save(self, out_dir: Path) -> None:
        """Checkpoint (EMA weights + config.json), training state and loss plot."""
        recent = self.losses[-100:]
        extra = {
            "train_time_s": round(self.elapsed_s, 1),
            "steps_per_s": round(self.step / self.elapsed_s, 3) if self.elapsed_s > 0 else None,
            "recent_loss": float(np.mean(recent)) if recent else None,
            "num_parameters": self.model.num_parameters(),
            "batch_size": self.config.batch_size,
            "torch_threads": torch.get_num_threads(),
            "dataset_path": str(self.data.path),
        }
        if self.condition_weights:
            extra["condition_weights"] = self.condition_weights
        save_checkpoint(self.ema.averaged, out_dir, self.task, self.step, self.fingerprint, extra)
        save_train_state(out_dir / TRAIN_STATE_FILE, self.state_dict())
        if self.losses:
            plot_losses(np.asarray(self.losses), out_dir / LOSS_PLOT_FILE, f"{self.task}: {self.step} steps")


def _resolve_config(
    data: ReplayBuffer,
    config: PolicyConfig | None,
    batch_size: int | None,
    state: dict[str, Any] | None,
    state_path: Path,
    overrides: dict[str, Any] | None = None,
) -> PolicyConfig:
    """The explicit config, else the resumed run's own config, else the dataset's default; then
    ``overrides`` (fields of :class:`PolicyConfig`), which a resumed run must already have."""
    overrides = overrides or {}
    if config is not None:
        config = config if batch_size is None else config.replace(batch_size=batch_size)
        return config.replace(**overrides) if overrides else config
    if state is None:
        return config_for_data(data, batch_size, **overrides)
    try:
        saved = PolicyConfig.from_dict(state["policy_config"])
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{state_path}: invalid policy_config: {exc}") from exc
    if batch_size is not None and batch_size != saved.batch_size:
        raise CheckpointError(
            f"{state_path}: run was started with batch size {saved.batch_size}, not {batch_size}"
        )
    if overrides and saved.replace(**overrides) != saved:
        raise CheckpointError(f"{state_path}: run was started without {overrides}")
    return saved


def train(
    task: str,
    data_dir: str | Path,
    out_dir: str | Path,
    steps: int,
    device: str = "cpu",
    seed: int = 0,
    batch_size: int | None = None,
    resume: bool = True,
    ckpt_every: int = 1000,
    config: PolicyConfig | None = None,
    progress: bool = True,
    stop_after: int | None = None,
    time_budget_s: float | None = None,
    num_threads: int | None = None,
    on_checkpoint: CheckpointHook | None = None,
    condition_weights: dict[str, float] | None = None,
    overrides: dict[str, Any] | None = None,
) -> Path:
    """Train a diffusion policy on ``<data_dir>/<task>.zarr`` into ``out_dir``; returns ``out_dir``.

    Args:
        steps: total optimizer steps (the cosine schedule spans these).
        batch_size: overrides ``config.batch_size`` (default 64).
        resume: continue from ``out_dir/train_state.pt`` when present (at its step, with that
            run's config unless ``config`` is given, which must then equal it).
        ckpt_every: steps between checkpoints (a final one is always written).
        config: architecture/recipe; default: the resumed run's, else derived from the dataset
            (image size, cameras).
        stop_after: stop after this many steps *in this call* (checkpointed; resume later).
        time_budget_s: stop (checkpointed) once this much wall time has been spent in this call.
        num_threads: torch intra-op threads (default: all cores this process may use).
        on_checkpoint: called with ``(out_dir, step)`` after each checkpoint is written, training
            paused (e.g. keeping candidates for selection: ``aba train --keep-every``).
            Not called for the interrupt checkpoint; called again for the resumed checkpoint (so
            the hook must skip work it has finished).
        condition_weights: condition → relative weight of its episodes in the batches (a
            pen-heavy mix: ``{"pen": 2.0}``); a resumed run must use the same.
        overrides: :class:`PolicyConfig` fields changed from the default (``{"crop_size": 92}``);
            a resumed run must already have them.

    Raises:
        DatasetError, CheckpointError, ValueError: bad inputs, named in the message.
    """
    if steps <= 0 or ckpt_every <= 0:
        raise ValueError(f"steps ({steps}) and ckpt_every ({ckpt_every}) must be positive")
    torch.set_num_threads(num_threads or cpu_count())
    _warn_if_busy()
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} requested but CUDA is not available")
    data = ReplayBuffer.open(dataset_path(data_dir, task)).load()
    if data.task != task:
        raise DatasetError(f"{data.path}: dataset attrs say task {data.task!r}, expected {task!r}")
    out = Path(out_dir)
    state_path = out / TRAIN_STATE_FILE
    state = load_train_state(state_path) if resume and state_path.exists() else None
    config = _resolve_config(data, config, batch_size, state, state_path, overrides)
    out.mkdir(parents=True, exist_ok=True)
    trainer = _Trainer(task, data, config, dev, seed, condition_weights)
    if state is not None:
        trainer.load_state_dict(state, state_path)
        log.info("resuming %s from step %d", state_path, trainer.step)
    n_params = trainer.model.num_parameters()
    log.info(
        "task %s: %d frames, %d episodes, %d samples; params %s; batch %d; %d threads",
        task, data.n_steps, data.n_episodes, len(trainer.dataset), n_params, config.batch_size,
        torch.get_num_threads(),
    )  # fmt: skip
    if trainer.step >= steps:
        log.info("already at step %d >= %d; nothing to do", trainer.step, steps)
        if not (out / "model.safetensors").exists():
            trainer.save(out)
        if on_checkpoint is not None:
            on_checkpoint(out, trainer.step)  # a hook that resumes finds its finished work itself
        return out
    if state is not None and on_checkpoint is not None:
        on_checkpoint(out, trainer.step)  # a hook interrupted at this checkpoint finishes its work first
    _run_loop(trainer, out, steps, ckpt_every, progress, stop_after, time_budget_s, on_checkpoint)
    return out


def _run_loop(
    trainer: _Trainer,
    out: Path,
    steps: int,
    ckpt_every: int,
    progress: bool,
    stop_after: int | None,
    time_budget_s: float | None,
    on_checkpoint: CheckpointHook | None = None,
) -> None:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    start_step, t_call, hook_s = trainer.step, time.perf_counter(), 0.0
    end = steps if stop_after is None else min(steps, start_step + stop_after)
    columns = [TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn()]
    columns += [TextColumn("loss {task.fields[loss]:.4f}"), TextColumn("{task.fields[rate]:.2f} it/s")]
    columns.append(TimeRemainingColumn())
    bar = Progress(*columns, disable=not progress)
    smooth = float(np.mean(trainer.losses[-50:])) if trainer.losses else float("nan")
    try:
        with bar:
            job = bar.add_task(
                f"train {trainer.task}", total=steps, completed=start_step, loss=smooth, rate=0.0
            )
            while trainer.step < end:
                t0 = time.perf_counter()
                loss = trainer.train_step(steps)
                trainer.elapsed_s += time.perf_counter() - t0
                smooth = loss if math.isnan(smooth) else 0.98 * smooth + 0.02 * loss
                rate = (trainer.step - start_step) / max(1e-9, time.perf_counter() - t_call - hook_s)
                bar.update(job, completed=trainer.step, loss=smooth, rate=rate)
                if not math.isfinite(loss):
                    raise FloatingPointError(f"loss became {loss} at step {trainer.step}")
                if trainer.step % ckpt_every == 0 and trainer.step < end:
                    trainer.save(out)
                    if on_checkpoint is not None:
                        t_hook = time.perf_counter()
                        bar.stop()
                        on_checkpoint(out, trainer.step)
                        bar.start()
                        hook_s += time.perf_counter() - t_hook
                if not progress and trainer.step % 100 == 0:
                    log.info("step %d loss %.4f (%.2f it/s)", trainer.step, smooth, rate)
                if time_budget_s is not None and time.perf_counter() - t_call >= time_budget_s:
                    log.info("time budget %.0f s reached at step %d", time_budget_s, trainer.step)
                    break
    except KeyboardInterrupt:
        log.warning("interrupted at step %d; saving a checkpoint to resume from", trainer.step)
        trainer.save(out)
        raise
    trainer.save(out)
    log.info(
        "saved %s at step %d (%.2f steps/s)", out, trainer.step, trainer.step / max(1e-9, trainer.elapsed_s)
    )
    if on_checkpoint is not None:
        on_checkpoint(out, trainer.step)
