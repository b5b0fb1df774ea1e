"""``python -m services.policy.export CHECKPOINT…``: export each checkpoint's networks to ONNX for
serving without torch (:mod:`.exported`), checked against torch on every installed runtime.

Needs torch (it loads the checkpoint). Writes into ``$ABA_CACHE/onnx/<model sha256[:24]>/`` (where
the policy service looks), or with ``--into-checkpoint`` into ``<checkpoint>/onnx/`` (what an
image without torch carries: ``deploy/images.sh`` runs it before the build). The policy service
runs it itself, in a child process, for a checkpoint it finds no export of.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def export_checkpoint(ckpt: Path, into_checkpoint: bool = False) -> Path:
    """Export one checkpoint; the manifest's path."""
    from .checkpoint import load_policy
    from .exported import ONNX_SUBDIR, default_folder
    from .onnx_inference import export

    policy, info = load_policy(ckpt)
    folder = Path(ckpt) / ONNX_SUBDIR if into_checkpoint else default_folder(info.model_sha256)
    return export(policy, info.model_sha256, folder)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.policy.export", description=__doc__.splitlines()[0])
    ap.add_argument("checkpoints", nargs="+", type=Path, help="checkpoint folders (each with config.json)")
    ap.add_argument("--into-checkpoint", action="store_true", help="write into <checkpoint>/onnx/, not the cache")
    args = ap.parse_args(argv)
    from .checkpoint_info import CheckpointError

    for ckpt in args.checkpoints:
        try:
            print(f"{ckpt}: {export_checkpoint(ckpt, args.into_checkpoint)}")
        except (CheckpointError, RuntimeError) as exc:
            print(f"error: {ckpt}: {exc}", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
