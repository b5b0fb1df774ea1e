"""LeRobot's ``DiffusionPolicy`` trained by LeRobot's own entry point (``lerobot-train``), sized
for 2 CPU cores, and the ABA checkpoint folder made from what it saved.

:data:`CPU_RECIPE` is the only departure from LeRobot's defaults, each for the CPU or for
nothing downloaded: no pretrained backbone weights (ResNet-18 from scratch with GroupNorm),
small U-Net dimensions, the project's 96 px images and 84 px crop, DDIM with 10 steps at
inference instead of DDPM's 100, and ``prediction_type = "sample"``, which learned the
conditioning sooner in this project's own policy (services/policy/config.py).

A run is resumable: :func:`train` with the same ``out`` goes on from LeRobot's last checkpoint
(its weights, optimiser, scheduler and RNG states) up to the new ``steps``.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

from ..checkpoint_info import CONFIG_FILE, FORMAT_VERSION, sha256_file
from . import ABA_META_FILE, LEROBOT_MODEL, LEROBOT_SUBDIR, LEROBOT_VERSION

log = logging.getLogger(__name__)

#: LeRobot ``--policy.*`` options that size its diffusion policy for 2 CPU cores
CPU_RECIPE = {
    "type": "diffusion",
    "device": "cpu",
    "push_to_hub": "false",
    "pretrained_backbone_weights": "null",
    "vision_backbone": "resnet18",
    "crop_shape": "[84,84]",
    "down_dims": "[64,128,256]",
    "diffusion_step_embed_dim": "64",
    "spatial_softmax_num_keypoints": "32",
    "noise_scheduler_type": "DDIM",
    "num_inference_steps": "10",
    "prediction_type": "sample",
}
LAST = Path("checkpoints") / "last" / "pretrained_model"


def train_command(dataset: Path, out: Path, steps: int, batch_size: int, save_freq: int, seed: int,
                  workers: int, policy: dict[str, str] | None = None) -> list[str]:
    """The ``lerobot-train`` argv of a run (a resumed one when ``out`` has a last checkpoint);
    ``policy``: ``--policy.*`` options over :data:`CPU_RECIPE` (a new run's only)."""
    argv = [sys.executable, "-m", "lerobot.scripts.lerobot_train"]
    last = out / LAST
    if (last / "train_config.json").is_file():
        argv += ["--resume=true", f"--config_path={last / 'train_config.json'}"]
    else:
        argv += [f"--dataset.repo_id=local/{dataset.name}", f"--dataset.root={dataset}",
                 "--dataset.video_backend=pyav", f"--output_dir={out}", f"--seed={seed}",
                 *(f"--policy.{k}={v}" for k, v in {**CPU_RECIPE, **(policy or {})}.items())]
    return [*argv, f"--steps={steps}", f"--batch_size={batch_size}", f"--save_freq={save_freq}",
            f"--num_workers={workers}", "--log_freq=50", "--wandb.enable=false", "--eval_freq=0"]


def train(dataset: Path, out: Path, steps: int, batch_size: int = 32, save_freq: int = 250, seed: int = 0,
          workers: int = 1, policy: dict[str, str] | None = None) -> Path:
    """Run ``lerobot-train`` (resuming from ``out`` when it has a checkpoint); returns LeRobot's
    last policy folder. The child's output streams to this process's."""
    argv = train_command(Path(dataset), Path(out), steps, batch_size, save_freq, seed, workers, policy)
    env = dict(os.environ, HF_HUB_OFFLINE="1", WANDB_MODE="disabled")
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    log.info("%s", " ".join(argv))
    subprocess.run(argv, check=True, env=env)
    return Path(out) / LAST


def trained_step(run: Path) -> int:
    """The training step LeRobot's last checkpoint of ``run`` holds."""
    state = run / "checkpoints" / "last" / "training_state" / "training_step.json"
    return int(json.loads(state.read_text())["step"])


def halve(model: Path) -> None:
    """Store a safetensors file's float32 tensors as float16, in place (LeRobot's loader copies
    them into the float32 model: the policy runs in float32 with weights rounded to float16)."""
    import torch
    from safetensors.torch import load_file, save_file

    tensors = {k: v.half() if v.dtype == torch.float32 else v for k, v in load_file(str(model)).items()}
    tmp = model.with_name(model.name + ".tmp")
    save_file(tensors, str(tmp), metadata={"format": "pt", "aba": "float32 weights stored as float16"})
    tmp.replace(model)


def package(pretrained: Path, dataset: Path, ckpt: Path, task: str, step: int, half: bool = True) -> Path:
    """The ABA checkpoint folder ``ckpt`` around LeRobot's policy folder ``pretrained``:
    ``<ckpt>/lerobot/`` (a copy, with the weights stored as float16 when ``half``) and
    ``<ckpt>/config.json`` naming the backend, the task, the demonstrations' fingerprint and the
    contract's fields (horizons, cameras, image size, D)."""
    lr = json.loads((pretrained / "config.json").read_text())
    meta = json.loads((dataset / ABA_META_FILE).read_text())
    info = json.loads((dataset / "meta" / "info.json").read_text())
    cams = [k.rsplit(".", 1)[-1] for k in lr["input_features"] if k.startswith("observation.images.")]
    shape = info["features"][f"observation.images.{cams[0]}"]["shape"]
    kp = int(lr["spatial_softmax_num_keypoints"])
    contract = {"obs_horizon": lr["n_obs_steps"], "pred_horizon": lr["horizon"], "action_horizon": lr["n_action_steps"],
                "cameras": cams, "image_size": list(shape[:2]), "crop_size": list(lr["crop_shape"]),
                "num_keypoints": kp, "camera_feature_dim": 2 * kp,
                "num_inference_steps": int(lr.get("num_inference_steps") or lr["num_train_timesteps"])}
    ckpt.mkdir(parents=True, exist_ok=True)
    dest = ckpt / LEROBOT_SUBDIR
    shutil.rmtree(dest, ignore_errors=True)
    shutil.copytree(pretrained, dest, ignore=shutil.ignore_patterns("train_config.json"))
    if half:
        halve(dest / LEROBOT_MODEL)
    doc = {"format_version": FORMAT_VERSION, "task": task, "backend": "lerobot", "policy_config": contract,
           "embed_dim": contract["camera_feature_dim"] * len(cams) + 10, "step": int(step),
           "dataset_fingerprint": meta.get("source_fingerprint") or "",
           "model_sha256": sha256_file(dest / LEROBOT_MODEL),
           "extra": {"lerobot_version": LEROBOT_VERSION, "policy_type": lr["type"],
                     "vision_backbone": lr["vision_backbone"], "down_dims": lr["down_dims"],
                     "weights_dtype": "float16" if half else "float32", "dataset": str(dataset),
                     "episodes": meta.get("source_episodes")}}
    (ckpt / CONFIG_FILE).write_text(json.dumps(doc, indent=2) + "\n")
    return ckpt
