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
from pathlib import Path

from aba_proto.keys import SPEC
from aba_runtime.service import Service
from aba_runtime.transport import TransportConfig

from .runtime import INFERENCE_BACKENDS, PolicyRuntime

DEFAULT_CHECKPOINTS = Path("checkpoints")


class PolicyService(Service):
    name = "policy"

    def __init__(self, transport: TransportConfig, namespace: str = "sim0", instance_id: str | None = None,
                 checkpoints: Path = DEFAULT_CHECKPOINTS, device: str = "cpu", workers: int = 4,
                 inference: str = "openvino", threads: int = 1) -> None:
        super().__init__(transport, namespace, instance_id, workers=workers)
        self.runtime = PolicyRuntime(checkpoints, device, inference, threads)

    def setup(self) -> None:
        self.queryable(SPEC.policy_encode, self.runtime.handle_encode)
        self.queryable(SPEC.policy_act, self.runtime.handle_act)
        self.queryable(SPEC.policy_act_from_embeddings, self.runtime.handle_act_from_embeddings)
        self.log.info("checkpoints under %s: %s", self.runtime.root, self.runtime.available_tasks() or "none")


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
                        help="threads per forward pass (default 1: on a shared 2-core machine one thread "
                             "per query beats two that contend)")


def build(args: argparse.Namespace, transport: TransportConfig) -> PolicyService:
    if args.threads < 1 or args.workers < 1:
        raise ValueError("--threads and --workers must be >= 1")
    return PolicyService(transport, args.namespace, args.instance_id, checkpoints=args.checkpoints, device=args.device,
                         workers=args.workers, inference=args.inference, threads=args.threads)
