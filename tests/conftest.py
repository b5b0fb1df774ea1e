"""Shared fixtures. The integration harness launches the real services as processes on 2 cores,
talking over real Zenoh sessions on loopback (multicast scouting off, a free port per test)."""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import pytest
import zenoh

from aba_runtime.launcher import Launcher
from aba_runtime.supervision import default_specs
from aba_runtime.transport import client_config, free_port, open_session

# pin the services to (at most) two cores, as on the CI machine
CPUS = "0,1" if (os.cpu_count() or 1) >= 2 else "0"
ROOT = Path(__file__).resolve().parents[1]
#: the shipped checkpoints (one folder per task)
CKPT = ROOT / "checkpoints"


def shipped_args(preload: Sequence[str] | None = (), **more: Sequence[str]) -> dict[str, list[str]]:
    """The launcher's extra arguments for the services on the shipped checkpoints: the policy, the
    detector and the matcher read ``checkpoints/``; the matcher preloads ``preload`` (``()``: its
    default, every task; None: none). ``more``: further arguments per service."""
    matcher = ["--checkpoints", str(CKPT)]
    matcher += ["--no-preload"] if preload is None else [a for task in preload for a in ("--preload", task)]
    out = {"policy": ["--checkpoints", str(CKPT)], "detector": ["--checkpoints", str(CKPT)], "matcher": matcher}
    for service, args in more.items():
        out.setdefault(service, []).extend(args)
    return out


def make_launcher(matchers: int = 1, extra: dict[str, list[str]] | None = None, **kw: Any) -> Launcher:
    """A launcher of every service on a private port and namespace, pinned to :data:`CPUS`;
    ``kw`` goes to :class:`Launcher` (``restart``, ``router``, ``env``, ...)."""
    return Launcher(**{"namespace": f"t{uuid.uuid4().hex[:10]}", "port": free_port(),
                       "specs": default_specs(matchers, extra), "cpus": CPUS, **kw})


def shipped_launcher(matchers: int = 1, preload: Sequence[str] | None = (), more: dict[str, Sequence[str]] | None = None,
                     **kw: Any) -> Launcher:
    """:func:`make_launcher` with the services on the shipped checkpoints (:func:`shipped_args`)."""
    return make_launcher(matchers, shipped_args(preload, **(more or {})), **kw)


@pytest.fixture
def system() -> Iterator[Launcher]:
    """All five services up and ready, on a private port and namespace."""
    with make_launcher() as launcher:
        launcher.wait_ready(60)
        yield launcher


@pytest.fixture(scope="module")
def shipped_system(request: pytest.FixtureRequest) -> Iterator[Launcher]:
    """The services on the shipped checkpoints, up and ready, for a whole test module; the module's
    ``SHIPPED`` dict, when it has one, holds :func:`shipped_launcher`'s arguments (``preload``,
    ``restart``, ``matchers``, ...)."""
    with shipped_launcher(**getattr(request.module, "SHIPPED", {})) as launcher:
        launcher.wait_ready(180)
        yield launcher


@pytest.fixture
def client(system: Launcher) -> Iterator[zenoh.Session]:
    """A client session attached to the system's hub."""
    session = open_session(client_config(system.endpoint))
    yield session
    session.close()


@pytest.fixture(scope="session")
def small_datasets(tmp_path_factory: pytest.TempPathFactory):
    """Small real datasets from the scripted demonstrators, in the `aba collect` layout
    (sweep-trash: 12 paper + 12 M&Ms; object-in-cup: 2 pen + 2 marker). The full ones take minutes."""
    from services.sim.collect import collect

    out = tmp_path_factory.mktemp("data")
    collect("sweep-trash", episodes=24, out=out, workers=2, progress=False)
    collect("object-in-cup", episodes=4, out=out, workers=2, progress=False)
    return out
