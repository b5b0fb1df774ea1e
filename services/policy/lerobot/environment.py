"""Where LeRobot's environment is, from the project's own: ``$ABA_LEROBOT_PYTHON``, else
``.venv-lerobot/bin/python`` in the working directory or beside this checkout (``make
lerobot-env`` makes it). This module imports neither torch nor lerobot."""

from __future__ import annotations

import os
import subprocess
from collections.abc import Sequence
from pathlib import Path

ENV_VAR = "ABA_LEROBOT_PYTHON"
VENV = ".venv-lerobot"
_CHECKOUT = Path(__file__).resolve().parents[3]


class LeRobotEnvError(RuntimeError):
    """LeRobot's environment is missing or broken (the message says how to make it)."""


def lerobot_python(required: bool = True) -> Path | None:
    """The interpreter of LeRobot's environment; LeRobotEnvError (or None) when there is none."""
    given = os.environ.get(ENV_VAR)
    candidates = [Path(given)] if given else [Path.cwd() / VENV / "bin" / "python", _CHECKOUT / VENV / "bin" / "python"]
    for c in candidates:
        if c.is_file() and os.access(c, os.X_OK):
            return c
    if required:
        raise LeRobotEnvError(f"no LeRobot environment ({' or '.join(map(str, candidates))} missing): make it with "
                              f"`make lerobot-env`, or set {ENV_VAR} to its python")
    return None


def run_in_env(module: str, args: Sequence[str], check: bool = True) -> int:
    """``python -m module args…`` in LeRobot's environment, its output streamed to this
    process's; the exit code (LeRobotEnvError when it fails and ``check``)."""
    python = lerobot_python()
    env = dict(os.environ, HF_HUB_OFFLINE="1", WANDB_MODE="disabled")
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    code = subprocess.run([str(python), "-m", module, *args], env=env).returncode
    if check and code != 0:
        raise LeRobotEnvError(f"`python -m {module} {' '.join(args)}` in {python.parent.parent} exited with {code}")
    return code
