"""The policy service's core, without transport: the diffusion policies of every task and the
answers to the wire's requests (:meth:`PolicyRuntime.handle_encode`, ``handle_act``,
``handle_act_from_embeddings``), which the Zenoh adapter (:mod:`.service`) serves."""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import numpy as np
import torch

from aba_proto import ActFromEmbeddingsRequest, ActReply, ActRequest, EncodeReply, EncodeRequest
from aba_runtime.service import RequestError

from .checkpoint import CheckpointError, load_policy
from .model import DiffusionPolicy

log = logging.getLogger(__name__)


#: how the networks run, fastest first: ``openvino`` (OpenVINO, :mod:`.onnx_inference`; the
#: default), ``onnx`` (ONNX Runtime) or ``torch``. Each falls back to the next where its runtime
#: is not installed, its check against torch fails or the device is not the CPU.
INFERENCE_BACKENDS = ("openvino", "onnx", "torch")


class PolicyRuntime:
    """The policies of every task, loaded lazily from ``<root>/<task>/`` (no transport here).

    ``inference``: ``openvino`` or ``onnx`` runs the U-Net and the encoders through OpenVINO or
    ONNX Runtime (same actions within ``onnx_inference.ACTION_TOLERANCE``; ``aba bench policy``
    compares their speed); where the runtime is not installed, or its check against torch fails,
    the policy takes the next backend of :data:`INFERENCE_BACKENDS` and says so once."""

    def __init__(self, root: Path, device: str = "cpu", inference: str = "openvino") -> None:
        if inference not in INFERENCE_BACKENDS:
            raise ValueError(f"inference must be one of {', '.join(INFERENCE_BACKENDS)}, not {inference!r}")
        self.root, self.device, self.inference = Path(root), device, inference
        self._policies: dict[str, DiffusionPolicy] = {}
        self._backend: dict[str, str] = {}  # task → the backend its policy runs on
        self._lock = threading.Lock()

    def backend(self, task: str) -> str:
        """The backend the task's policy runs on (one of :data:`INFERENCE_BACKENDS`), once loaded."""
        return self._backend.get(task, "")

    def _accelerated(self, policy: DiffusionPolicy, sha: str, task: str) -> str:
        if str(self.device) != "cpu":
            return "torch"
        from . import onnx_inference

        for backend in INFERENCE_BACKENDS[INFERENCE_BACKENDS.index(self.inference):-1]:
            runtime = onnx_inference.RUNTIME_OF_BACKEND[backend]
            if not onnx_inference.available(runtime):
                log.warning("%s is not installed: %s does not run on it", runtime, task)
                continue
            try:
                onnx_inference.accelerate(policy, sha, threads=torch.get_num_threads(), runtime=runtime)
            except Exception as exc:  # an export or a check that failed: the next backend (torch is always there)
                log.warning("%s not used for %s (%s: %s)", runtime, task, type(exc).__name__, exc)
                continue
            return backend
        return "torch"

    def available_tasks(self) -> list[str]:
        return sorted(p.name for p in self.root.glob("*") if (p / "config.json").is_file()) if self.root.is_dir() else []

    def get(self, task: str) -> DiffusionPolicy:
        with self._lock:
            if task not in self._policies:
                ckpt = self.root / task
                if not (ckpt / "config.json").is_file():
                    raise RequestError(f"no checkpoint for task {task!r} under {self.root} (have: {self.available_tasks()})",
                                       code="unknown-task")
                try:
                    policy, info = load_policy(ckpt, task=task, device=self.device)
                except CheckpointError as exc:
                    raise RequestError(str(exc), code="bad-checkpoint") from None
                self._backend[task] = self._accelerated(policy, info.model_sha256, task)
                self._policies[task] = policy
            return self._policies[task]

    @staticmethod
    def _generator(seed: int) -> torch.Generator:
        return torch.Generator().manual_seed(int(seed) & 0x7FFF_FFFF_FFFF_FFFF)

    def encode(self, task: str, images: dict[str, np.ndarray], proprio: np.ndarray) -> np.ndarray:
        """(B, H, W, 3) images per camera + (B, 10) proprio → (B, D) float32."""
        policy = self.get(task)
        try:
            with torch.inference_mode():
                return policy.encode(images, proprio).cpu().numpy().astype(np.float32)
        except ValueError as exc:
            raise RequestError(str(exc), code="bad-shape") from None

    def act(self, task: str, images: dict[str, np.ndarray], proprio: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """One history (To, H, W, 3) / (To, 10) → (actions (1, Tp, 10), z (1, To, D))."""
        policy = self.get(task)
        try:
            with torch.inference_mode():
                z = policy.encode_history({c: v[None] for c, v in images.items()}, proprio[None])
                actions = policy.act_from_embeddings(z, generator=self._generator(seed))
        except ValueError as exc:
            raise RequestError(str(exc), code="bad-shape") from None
        return actions.cpu().numpy().astype(np.float32), z.cpu().numpy().astype(np.float32)

    def act_from_embeddings(self, task: str, z: np.ndarray, seed: int, shared_noise: bool = False) -> np.ndarray:
        """(B, To, D) → (B, Tp, 10); with ``shared_noise`` every row starts from one noise draw."""
        policy = self.get(task)
        c = policy.config
        noise = None
        if shared_noise:
            one = torch.randn((1, c.pred_horizon, c.action_dim), generator=self._generator(seed))
            noise = one.expand(z.shape[0], -1, -1).contiguous()
        try:
            with torch.inference_mode():
                out = policy.act_from_embeddings(z, generator=self._generator(seed), noise=noise)
        except ValueError as exc:
            raise RequestError(str(exc), code="bad-shape") from None
        return out.cpu().numpy().astype(np.float32)

    def execute_window(self, task: str) -> tuple[int, int]:
        sl = self.get(task).config.action_slice
        return int(sl.start), int(sl.stop - sl.start)

    # ------------------------------------------------------------------ the requests of the wire
    def _reply(self, request_id: str, task: str, actions: np.ndarray, z: np.ndarray, t0: float) -> ActReply:
        start, length = self.execute_window(task)
        return ActReply(request_id, actions=actions, z=z, execute_start=start, execute_len=length,
                        latency_ms=(time.perf_counter() - t0) * 1e3)

    def handle_encode(self, req: EncodeRequest) -> EncodeReply:
        return EncodeReply(req.request_id, z=self.encode(req.task, req.images, req.proprio))

    def handle_act(self, req: ActRequest) -> ActReply:
        t0 = time.perf_counter()
        actions, z = self.act(req.task, req.images, req.proprio, req.seed)
        return self._reply(req.request_id, req.task, actions, z, t0)

    def handle_act_from_embeddings(self, req: ActFromEmbeddingsRequest) -> ActReply:
        t0 = time.perf_counter()
        actions = self.act_from_embeddings(req.task, req.z, req.seed, req.shared_noise)
        return self._reply(req.request_id, req.task, actions, req.z, t0)
