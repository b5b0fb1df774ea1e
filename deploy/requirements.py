"""``python3 requirements.py [EXTRA…]``: print the project's dependencies (the core, and each
named extra's) and setuptools (to build the project without a network: ``--no-build-isolation``)
from ``pyproject.toml`` beside it, one per line, for ``pip install -r`` in an image build (the
Dockerfile installs them before the code, pinned by ``-c requirements.lock``)."""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path


def requirements(pyproject: Path, extras: list[str]) -> list[str]:
    project = tomllib.loads(pyproject.read_text())["project"]
    known = project.get("optional-dependencies", {})
    unknown = [e for e in extras if e not in known]
    if unknown:
        raise SystemExit(f"unknown extra(s) {unknown}; pyproject.toml has {sorted(known)}")
    return [*project["dependencies"], *(d for e in extras for d in known[e]), "setuptools"]


if __name__ == "__main__":
    here = Path(__file__).resolve().parent
    path = here / "pyproject.toml" if (here / "pyproject.toml").is_file() else here.parent / "pyproject.toml"
    print("\n".join(requirements(path, sys.argv[1:])))
