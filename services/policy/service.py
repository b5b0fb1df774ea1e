"""The policy service's Zenoh adapter: the diffusion policy's embedding and action APIs.

Keys (proto/KEYS.md): ``policy/encode`` (EncodeRequest → EncodeReply), ``policy/act``
(ActRequest → ActReply) and ``policy/act_from_embeddings`` (ActFromEmbeddingsRequest →
ActReply; B histories in one batched pass, which is also the behaviour-mode batch API).

One process serves every task whose checkpoint it finds: ``<checkpoints>/<task>/`` (loaded on
first use, validated by ``load_policy``; a missing or bad checkpoint is refused with its reason).
Queries run on a small thread pool, so a slow query does not hold the others' decoding and
replies; torch and ONNX Runtime release the GIL and run concurrent forward passes in parallel,
OpenVINO (the default) runs one forward pass of a network at a time (see ``onnx_inference._Session``).
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from pathlib import Path

import numpy as np
import torch

from aba.runtime.service import RequestError, Service
from aba.runtime.transport import TransportConfig
from aba_proto import (
    ActFromEmbeddingsRequest,
    ActReply,
    ActRequest,
    EncodeReply,
    EncodeRequest,
)
from aba_proto.keys import SPEC

from .checkpoint import CheckpointError, load_policy
from .model import DiffusionPolicy

DEFAULT_CHECKPOINTS = Path("checkpoints")
log = logging.getLogger(__name__)


#: how the networks run, fastest first: ``openvino`` (OpenVINO, :mod:`.onnx_inference`; the
#: default), ``onnx`` (ONNX Runtime) or ``torch``. Each falls back to the next where its runtime
#: is not installed, its check against torch fails or the device is not the CPU.
INFERENCE_BACKENDS = ("openvino", "onnx", "torch")


class PolicyRuntime:
    """The policies of every task, loaded lazily from ``<root>/<task>/`` (no transport here).

    ``inference``: ``openvino`` or ``onnx`` runs the U-Net and the encoders through OpenVINO or
    ONNX Runtime (same actions within ``onnx_inference.ACTION_TOLERANCE``; on this CPU ONNX Runtime
    is about twice as fast as torch, OpenVINO faster again); where the runtime is not installed, or
    its check against torch fails, the policy takes the next backend of :data:`INFERENCE_BACKENDS`
    and says so once."""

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


class PolicyService(Service):
    name = "policy"

    def __init__(self, transport: TransportConfig, namespace: str = "sim0", instance_id: str | None = None,
                 checkpoints: Path = DEFAULT_CHECKPOINTS, device: str = "cpu", workers: int = 4,
                 inference: str = "openvino") -> None:
        super().__init__(transport, namespace, instance_id, workers=workers)
        self.runtime = PolicyRuntime(checkpoints, device, inference)

    def setup(self) -> None:
        self.queryable(SPEC.policy_encode, self._encode)
        self.queryable(SPEC.policy_act, self._act)
        self.queryable(SPEC.policy_act_from_embeddings, self._act_from_embeddings)
        self.log.info("checkpoints under %s: %s", self.runtime.root, self.runtime.available_tasks() or "none")

    def _encode(self, req: EncodeRequest | None) -> EncodeReply:
        assert req is not None
        return EncodeReply(req.request_id, z=self.runtime.encode(req.task, req.images, req.proprio))

    def _reply(self, request_id: str, task: str, actions: np.ndarray, z: np.ndarray, t0: float) -> ActReply:
        start, length = self.runtime.execute_window(task)
        return ActReply(request_id, actions=actions, z=z, execute_start=start, execute_len=length,
                        latency_ms=(time.perf_counter() - t0) * 1e3)

    def _act(self, req: ActRequest | None) -> ActReply:
        assert req is not None
        t0 = time.perf_counter()
        actions, z = self.runtime.act(req.task, req.images, req.proprio, req.seed)
        return self._reply(req.request_id, req.task, actions, z, t0)

    def _act_from_embeddings(self, req: ActFromEmbeddingsRequest | None) -> ActReply:
        assert req is not None
        t0 = time.perf_counter()
        actions = self.runtime.act_from_embeddings(req.task, req.z, req.seed, req.shared_noise)
        return self._reply(req.request_id, req.task, actions, req.z, t0)


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoints", type=Path, default=DEFAULT_CHECKPOINTS,
                        help="folder with one checkpoint folder per task (default ./checkpoints)")
    parser.add_argument("--device", default="cpu", help="torch device (default cpu)")
    parser.add_argument("--workers", type=int, default=4, help="concurrent queries served")
    parser.add_argument("--inference", choices=INFERENCE_BACKENDS, default="openvino",
                        help="run the networks on OpenVINO (default: the fastest here), ONNX Runtime (about twice "
                             "torch's speed) or torch; the same actions within 1e-4; a runtime that is missing "
                             "falls back to the next")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads per forward pass (default 1: on a shared 2-core machine one thread "
                             "per query beats two that contend)")


def build(args: argparse.Namespace, transport: TransportConfig) -> PolicyService:
    if args.threads < 1 or args.workers < 1:
        raise ValueError("--threads and --workers must be >= 1")
    torch.set_num_threads(args.threads)
    return PolicyService(transport, args.namespace, args.instance_id, checkpoints=args.checkpoints, device=args.device,
                         workers=args.workers, inference=args.inference)
