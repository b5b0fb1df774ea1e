"""``python -m services.policy.lerobot export|import|train …`` in LeRobot's environment (``aba
lerobot …`` runs it there from the project's)."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.policy.lerobot")
    sub = parser.add_subparsers(dest="command", required=True)
    ex = sub.add_parser("export", help="a replay buffer → a LeRobotDataset (LeRobot's writer)")
    ex.add_argument("buffer", type=Path, help="<task>.zarr")
    ex.add_argument("out", type=Path, help="the dataset's folder (must not exist unless --overwrite)")
    ex.add_argument("--episodes", type=int, default=None, help="only the first N episodes")
    ex.add_argument("--repo-id", default=None)
    ex.add_argument("--overwrite", action="store_true")
    im = sub.add_parser("import", help="a LeRobotDataset → a replay buffer (LeRobot's loader)")
    im.add_argument("dataset", type=Path)
    im.add_argument("out", type=Path, help="the replay buffer to write, <task>.zarr")
    tr = sub.add_parser("train", help="LeRobot's DiffusionPolicy by lerobot-train (resumable), then the ABA checkpoint")
    tr.add_argument("dataset", type=Path, help="a LeRobotDataset made by export")
    tr.add_argument("--task", required=True)
    tr.add_argument("--run", type=Path, required=True, help="LeRobot's output folder (resumed when it has a checkpoint)")
    tr.add_argument("--ckpt", type=Path, required=True, help="the ABA checkpoint folder to write")
    tr.add_argument("--steps", type=int, required=True, help="train up to this step")
    tr.add_argument("--batch-size", type=int, default=32)
    tr.add_argument("--save-freq", type=int, default=250)
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--workers", type=int, default=1)
    tr.add_argument("--policy", action="append", default=[], metavar="KEY=VALUE",
                    help="a LeRobot --policy.KEY option over the CPU recipe (repeatable; a new run's only)")
    tr.add_argument("--package-only", action="store_true", help="write the checkpoint from the run's last save")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        if args.command == "export":
            from .dataset import export_dataset

            print(export_dataset(args.buffer, args.out, args.repo_id, args.episodes, args.overwrite))
        elif args.command == "import":
            from .dataset import import_dataset

            print(import_dataset(args.dataset, args.out).path)
        else:
            from .training import LAST, package, train, trained_step

            if args.steps < 1 or args.batch_size < 1:
                parser.error("--steps and --batch-size must be >= 1")
            bad = [p for p in args.policy if "=" not in p]
            if bad:
                parser.error(f"--policy takes KEY=VALUE, got {bad[0]!r}")
            policy = dict(p.split("=", 1) for p in args.policy)
            last = args.run / LAST if args.package_only else train(
                args.dataset, args.run, args.steps, args.batch_size, args.save_freq, args.seed, args.workers, policy)
            print(package(last, args.dataset, args.ckpt, args.task, trained_step(args.run)))
    except (FileNotFoundError, FileExistsError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
