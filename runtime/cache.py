"""The project's cache folder (``$ABA_CACHE``, default ``~/.cache/aba``): what is made once per
machine and can always be made again — the zenohd build ``.ci/run`` installs, the shared
uncompressed copies of mask indexes (``aba_domain.npz``), the policy's ONNX exports."""

from __future__ import annotations

import os
from pathlib import Path


def cache_root() -> Path:
    """``$ABA_CACHE``, default ``~/.cache/aba``."""
    return Path(os.environ.get("ABA_CACHE", "").strip() or Path.home() / ".cache" / "aba")
