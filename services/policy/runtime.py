"""The policy service's core, without transport: the diffusion policies of every task and the
answers to the wire's requests (:meth:`PolicyRuntime.handle_encode`, ``handle_act``,
``handle_act_from_embeddings``), which the Zenoh adapter (:mod:`.service`) serves."""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from aba_proto import ActFromEmbeddingsRequest, ActReply, ActRequest, EncodeReply, EncodeRequest
from aba_runtime.service import RequestError

from . import networks
from .checkpoint_info import CheckpointError, read_checkpoint_info
from .exported import ExportedPolicy, ExportError, export_folder
from .networks import RUNTIME_OF_BACKEND

log = logging.getLogger(__name__)


#: how the networks run, fastest first: ``openvino`` (OpenVINO; the default), ``onnx`` (ONNX
#: Runtime), both on the exported networks without torch (:mod:`.exported`), or ``torch``. Each
#: falls back to the next where its runtime is not installed, the export was not checked on it, or
#: the device is not the CPU.
INFERENCE_BACKENDS = ("openvino", "onnx", "torch")


class PolicyRuntime:
    """The policies of every task, loaded lazily from ``<root>/<task>/`` (no transport here).

    ``inference``: ``openvino`` or ``onnx`` serves the checkpoint's exported networks (found in
    ``<checkpoint>/onnx/`` or the cache; made by ``python -m services.policy.export`` in a child
    process when torch is installed and there is none), so this process never imports torch; the
    same actions as torch's within the checkpoint regression test's tolerance. ``torch`` serves the
    torch model (``device``, ``threads`` threads)."""

    def __init__(self, root: Path, device: str = "cpu", inference: str = "openvino", threads: int = 1) -> None:
        if inference not in INFERENCE_BACKENDS:
            raise ValueError(f"inference must be one of {', '.join(INFERENCE_BACKENDS)}, not {inference!r}")
        self.root, self.device, self.inference, self.threads = Path(root), device, inference, threads
        self._policies: dict[str, Any] = {}  # task → ExportedPolicy or TorchPolicy
        self._backend: dict[str, str] = {}  # task → the backend its policy runs on
        self._lock = threading.Lock()

    def backend(self, task: str) -> str:
        """The backend the task's policy runs on (one of :data:`INFERENCE_BACKENDS`, or ``lerobot``
        for a LeRobot policy folder), once loaded."""
        return self._backend.get(task, "")

    def available_tasks(self) -> list[str]:
        return sorted(p.name for p in self.root.glob("*") if (p / "config.json").is_file()) if self.root.is_dir() else []

    def get(self, task: str) -> Any:
        """The task's policy (its numpy methods: encode, encode_history, act_from_embeddings)."""
        with self._lock:
            if task not in self._policies:
                ckpt = self.root / task
                if not (ckpt / "config.json").is_file():
                    raise RequestError(f"no checkpoint for task {task!r} under {self.root} (have: {self.available_tasks()})",
                                       code="unknown-task")
                try:
                    self._policies[task], self._backend[task] = self.load_checkpoint(ckpt, task)
                except CheckpointError as exc:
                    raise RequestError(str(exc), code="bad-checkpoint") from None
            return self._policies[task]

    def load_checkpoint(self, ckpt: Path, task: str) -> tuple[Any, str]:
        """The policy of the checkpoint folder ``ckpt`` on this runtime's first backend that
        serves it, and that backend's name (what :meth:`get` caches per task)."""
        info = read_checkpoint_info(ckpt, task=task)
        if info.backend == "lerobot":  # LeRobot's policy, on torch in LeRobot's environment
            try:
                from .lerobot.policy import LeRobotPolicy
            except ImportError as exc:
                raise CheckpointError(f"{ckpt} is a LeRobot policy and LeRobot is not installed here ({exc}): run "
                                      "the policy service in LeRobot's environment (make lerobot-env; aba rollout "
                                      "--policy-backend lerobot)") from None
            log.info("%s: %s's LeRobot policy on torch", task, ckpt)
            return LeRobotPolicy(ckpt, task, self.threads), "lerobot"
        first = INFERENCE_BACKENDS.index(self.inference)
        for backend in INFERENCE_BACKENDS[first:-1] if str(self.device) == "cpu" else ():
            runtime = RUNTIME_OF_BACKEND[backend]
            if not networks.available(runtime):
                log.warning("%s is not installed: %s does not run on it", runtime, task)
                continue
            try:
                policy = ExportedPolicy(ckpt, export_folder(ckpt, info.model_sha256), runtime, self.threads)
            except (ExportError, RuntimeError, OSError) as exc:
                log.warning("%s not used for %s (%s)", runtime, task, exc)
                continue
            log.info("%s: %s's exported networks on %s, without torch", task, ckpt, runtime)
            return policy, backend
        from .torch_policy import TorchPolicy  # imports torch

        return TorchPolicy(ckpt, task, self.device, self.threads), "torch"

    def encode(self, task: str, images: dict[str, np.ndarray], proprio: np.ndarray) -> np.ndarray:
        """(B, H, W, 3) images per camera + (B, 10) proprio → (B, D) float32."""
        policy = self.get(task)
        try:
            return policy.encode(images, proprio)
        except ValueError as exc:
            raise RequestError(str(exc), code="bad-shape") from None

    def act(self, task: str, images: dict[str, np.ndarray], proprio: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """One history (To, H, W, 3) / (To, 10) → (actions (1, Tp, 10), z (1, To, D))."""
        policy = self.get(task)
        try:
            z = policy.encode_history({c: v[None] for c, v in images.items()}, proprio[None])
            return policy.act_from_embeddings(z, seed), z
        except ValueError as exc:
            raise RequestError(str(exc), code="bad-shape") from None

    def act_from_embeddings(self, task: str, z: np.ndarray, seed: int, shared_noise: bool = False) -> np.ndarray:
        """(B, To, D) → (B, Tp, 10); with ``shared_noise`` every row starts from one noise draw."""
        policy = self.get(task)
        try:
            return policy.act_from_embeddings(z, seed, shared_noise)
        except ValueError as exc:
            raise RequestError(str(exc), code="bad-shape") from None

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
