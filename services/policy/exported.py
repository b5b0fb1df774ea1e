"""The diffusion policy served without torch: its networks exported to ONNX, the rest in numpy.

An export folder (``python -m services.policy.export``, which needs torch; by default
``$ABA_CACHE/onnx/<model sha256[:24]>/``, or ``<checkpoint>/onnx/`` for an image) holds
``unet.onnx``, ``encoder-<cam>.onnx`` and ``manifest.json``: the checkpoint's model sha256, each
file's sha256 and the runtimes each network was checked on against torch (≤ 1e-4).
:class:`ExportedPolicy` runs them on ONNX Runtime or OpenVINO (:mod:`.networks`) with the
checkpoint's normalisers (read from ``model.safetensors`` by ``safetensors.numpy``), the centre
crop, and :mod:`.sampling`'s DDIM and seeded noise, which reproduce torch's: a seed's actions are
the checkpoint regression test's within its tolerance (``tests/unit/test_policy_exported.py``).

Shapes: images ``{cam: (B, H, W, 3)}`` uint8; proprio ``(B, 10)``; histories add ``To`` after
``B``; embeddings ``(B, To, D)``; actions ``(B, Tp, 10)`` float32, unnormalised.
"""

from __future__ import annotations

import importlib.util
import json
import logging
import subprocess
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from aba_runtime.cache import cache_root

from .checkpoint_info import MODEL_FILE, CheckpointError, read_checkpoint_info, sha256_file
from .contract import check_embeddings, check_frames, encode_history
from .networks import NetworkSession
from .sampling import Ddim, torch_randn

log = logging.getLogger(__name__)
MANIFEST = "manifest.json"
ONNX_SUBDIR = "onnx"  # <checkpoint>/onnx/: an export that travels with the checkpoint (an image's)
EXPORT_TIMEOUT_S = 600.0
EXPORT_VERSION = 1
_EPS = 1e-6  # the normaliser's constant-dimension threshold (normalizer.MinMaxNormalizer)


class ExportError(CheckpointError):
    """An export folder that is missing, incomplete, or not this checkpoint's."""


def default_folder(model_sha256: str, cache: Path | None = None) -> Path:
    """Where a checkpoint's exported networks are cached: ``$ABA_CACHE/onnx/<model sha256[:24]>/``."""
    return (cache or cache_root()) / "onnx" / model_sha256[:24]


def export_folder(ckpt: Path, model_sha256: str) -> Path:
    """The folder of a whole export of this checkpoint: ``<ckpt>/onnx/``, else the cache's; with
    neither, made in a child process (``python -m services.policy.export``, which needs torch),
    so this process never imports torch. ExportError when there is none and none can be made."""
    candidates = [Path(ckpt) / ONNX_SUBDIR, default_folder(model_sha256)]
    for folder in candidates:
        try:
            check_export(folder, model_sha256)
            return folder
        except ExportError:
            continue
    if importlib.util.find_spec("torch") is None:
        raise ExportError(f"{ckpt}: no exported networks in {' or '.join(map(str, candidates))}, and no torch here to "
                          f"make them: run `python -m services.policy.export {ckpt} --into-checkpoint` where torch is")
    log.info("%s: exporting its networks to %s (once)", ckpt, candidates[1])
    try:
        proc = subprocess.run([sys.executable, "-m", "services.policy.export", str(ckpt)], capture_output=True,
                              text=True, timeout=EXPORT_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        raise ExportError(f"{ckpt}: exporting its networks took over {EXPORT_TIMEOUT_S:g} s") from None
    if proc.returncode != 0:
        raise ExportError(f"{ckpt}: exporting its networks failed: {(proc.stderr or proc.stdout).strip()[-500:]}")
    check_export(candidates[1], model_sha256)
    return candidates[1]


def write_manifest(folder: Path, model_sha256: str, cameras: Sequence[str], checked: Sequence[str],
                   failed: Mapping[str, str] | None = None) -> Path:
    """``manifest.json`` for the networks in ``folder`` (written last: its presence says the export
    is whole); ``checked``: the runtimes they matched torch on, ``failed``: why the others did not."""
    files = ["unet.onnx", *(f"encoder-{cam}.onnx" for cam in cameras)]
    doc = {"version": EXPORT_VERSION, "model_sha256": model_sha256, "checked_on": list(checked),
           "failed": dict(failed or {}), "files": {f: sha256_file(folder / f) for f in files}}
    path = folder / MANIFEST
    tmp = path.with_name(f".{MANIFEST}.tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    tmp.replace(path)
    return path


def check_export(folder: Path, model_sha256: str) -> dict:
    """The manifest of a whole export of the model ``model_sha256``; ExportError says what is wrong."""
    path = Path(folder) / MANIFEST
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise ExportError(f"{folder}: no exported networks (no {MANIFEST})") from None
    except (OSError, ValueError) as exc:
        raise ExportError(f"{path}: unreadable ({exc})") from None
    if not isinstance(doc, dict) or doc.get("version") != EXPORT_VERSION:
        raise ExportError(f"{path}: not a version-{EXPORT_VERSION} export manifest")
    if doc.get("model_sha256") != model_sha256:
        raise ExportError(f"{path}: exported from model {str(doc.get('model_sha256'))[:12]}…, "
                          f"not this checkpoint's {model_sha256[:12]}…")
    for name, digest in dict(doc.get("files") or {}).items():
        if not (Path(folder) / name).is_file() or sha256_file(Path(folder) / name) != digest:
            raise ExportError(f"{Path(folder) / name}: missing or changed since the export")
    return doc


class ExportedPolicy:
    """One task's policy on an ONNX runtime; the same methods as the torch policy, in numpy."""

    def __init__(self, ckpt: Path, folder: Path, runtime: str = "onnxruntime", threads: int = 1) -> None:
        from safetensors.numpy import load_file

        info = read_checkpoint_info(ckpt)
        self.info, self.config, self.folder, self.runtime = info, info.config, Path(folder), runtime
        manifest = check_export(self.folder, info.model_sha256)
        if runtime not in manifest.get("checked_on", []):
            why = manifest.get("failed", {}).get(runtime, "not installed where it was exported")
            raise ExportError(f"{self.folder}: the export was not checked against torch on {runtime} ({why})")
        model = Path(ckpt) / MODEL_FILE
        if not model.is_file() or sha256_file(model) != info.model_sha256:
            raise CheckpointError(f"{model}: missing, or its sha256 does not match config.json's")
        c = self.config
        weights = load_file(str(model))
        self._proprio = _MinMax(weights["proprio_normalizer.min"], weights["proprio_normalizer.max"])
        self._action = _MinMax(weights["action_normalizer.min"], weights["action_normalizer.max"])
        self.unet = NetworkSession(self.folder / "unet.onnx", ["x", "t", "cond"], threads, runtime)
        self.encoders = {cam: NetworkSession(self.folder / f"encoder-{cam}.onnx", ["image"], threads, runtime)
                         for cam in c.cameras}
        self.ddim = Ddim(c.num_train_timesteps, c.num_inference_steps, c.beta_schedule, c.prediction_type,
                         c.clip_sample)

    def encode(self, images: Mapping[str, np.ndarray], proprio: np.ndarray) -> np.ndarray:
        """``{cam: (B, H, W, 3)}`` uint8 + ``(B, 10)`` → ``(B, D)`` float32."""
        q, frames = check_frames(images, proprio, self.config)
        feats = [self.encoders[cam](self._crop(img)) for cam, img in frames.items()]
        feats.append(self._proprio.normalize(q))
        return np.concatenate(feats, axis=-1).astype(np.float32)

    def _crop(self, img: np.ndarray) -> np.ndarray:
        """(N, H, W, 3) → (N, 3, h, w) float32 in [0, 1], centred (encoder.to_float_nchw, center_crop)."""
        x = img.transpose(0, 3, 1, 2).astype(np.float32)
        if img.dtype == np.uint8:
            x /= np.float32(255.0)
        h, w = self.config.crop_size
        top, left = (x.shape[-2] - h) // 2, (x.shape[-1] - w) // 2
        return x[..., top:top + h, left:left + w]

    def encode_history(self, images: Mapping[str, np.ndarray], proprio: np.ndarray) -> np.ndarray:
        """``{cam: (B, To, H, W, 3)}`` + ``(B, To, 10)`` → ``(B, To, D)``."""
        return encode_history(self.encode, images, proprio)

    def act_from_embeddings(self, z_hist: np.ndarray, seed: int, shared_noise: bool = False) -> np.ndarray:
        """``(B, To, D)`` → ``(B, Tp, 10)`` by DDIM from the seed's noise (one draw for every row
        with ``shared_noise``; otherwise one ``(B, Tp, 10)`` draw, as torch draws it)."""
        c = self.config
        z = check_embeddings(z_hist, c.obs_horizon, c.embed_dim)
        b = z.shape[0]
        if shared_noise:
            x = np.repeat(torch_randn((1, c.pred_horizon, c.action_dim), seed), b, axis=0)
        else:
            x = torch_randn((b, c.pred_horizon, c.action_dim), seed)
        cond = z.reshape(b, -1)
        for t in self.ddim.timesteps:
            x = self.ddim.step(self.unet(x, np.float32(t), cond), int(t), x)
        return self._action.unnormalize(x)


class _MinMax:
    """normalizer.MinMaxNormalizer's map from its ``min``/``max`` buffers, in numpy."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray) -> None:
        self.lo, rng = lo.astype(np.float32), (hi - lo).astype(np.float32)
        self.constant = rng <= _EPS
        self.scale = np.where(self.constant, np.float32(1.0), np.float32(2.0) / np.maximum(rng, _EPS)).astype(np.float32)
        self.offset = np.where(self.constant, -self.lo, np.float32(-1.0) - self.lo * self.scale).astype(np.float32)

    def normalize(self, x: np.ndarray) -> np.ndarray:
        return (x * self.scale + self.offset).astype(np.float32)

    def unnormalize(self, y: np.ndarray) -> np.ndarray:
        return np.where(self.constant, self.lo, (y - self.offset) / self.scale).astype(np.float32)
