"""The real router, ``zenohd`` 1.10.2 (what ``compose.yaml`` runs), for tests and benchmarks.

:func:`find_zenohd` looks for the binary: ``$ABA_ZENOHD``, the cache ``.ci/run`` builds into
(``$ABA_CACHE`` or ``~/.cache/aba``, ``zenohd-1.10.2/bin/zenohd``), or ``zenohd`` on the PATH.
:func:`zenohd_argv` runs it with ``deploy/zenohd.json5`` and per-run overrides (``--cfg KEY:VALUE``,
a JSON5 value each), e.g. the listen endpoint and the paths of the secrets.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path

from aba_runtime.cache import cache_root

ZENOHD_VERSION = "1.10.2"
DEPLOY_CONFIG = Path(__file__).resolve().parents[1] / "deploy" / "zenohd.json5"


def find_zenohd() -> str | None:
    """The zenohd binary to use, or None when there is none here."""
    cache = cache_root() / f"zenohd-{ZENOHD_VERSION}" / "bin" / "zenohd"
    for candidate in (os.environ.get("ABA_ZENOHD"), str(cache), shutil.which("zenohd")):
        if candidate and Path(candidate).is_file() and os.access(candidate, os.X_OK):
            return candidate
    return None


def deploy_overrides(endpoint: str | Sequence[str], secrets: Path) -> dict[str, str]:
    """The overrides that run ``deploy/zenohd.json5`` on ``endpoint`` (one, or several) with the
    files of ``aba credentials --tls --out SECRETS`` instead of the compose secrets."""
    endpoints = [endpoint] if isinstance(endpoint, str) else list(endpoint)
    return {"listen/endpoints": json.dumps(endpoints),
            "transport/auth/usrpwd/dictionary_file": json.dumps(str(secrets / "users")),
            "transport/link/tls/listen_private_key": json.dumps(str(secrets / "router.key")),
            "transport/link/tls/listen_certificate": json.dumps(str(secrets / "router.pem"))}


def zenohd_argv(binary: str, overrides: Mapping[str, str], config: Path = DEPLOY_CONFIG) -> list[str]:
    """``zenohd -c CONFIG --cfg KEY:VALUE …``."""
    return [binary, "-c", str(config), *[a for k, v in overrides.items() for a in ("--cfg", f"{k}:{v}")]]
