"""Shared fixtures. The integration harness launches the real services as processes on 2 cores,
talking over real Zenoh sessions on loopback (multicast scouting off, a free port per test)."""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator

import pytest
import zenoh

from aba_runtime.launcher import Launcher, default_specs
from aba_runtime.transport import client_config, free_port, open_session

# pin the services to (at most) two cores, as on the CI machine
CPUS = "0,1" if (os.cpu_count() or 1) >= 2 else "0"


def make_launcher(matchers: int = 1, extra: dict[str, list[str]] | None = None) -> Launcher:
    return Launcher(namespace=f"t{uuid.uuid4().hex[:10]}", port=free_port(), specs=default_specs(matchers, extra),
                    cpus=CPUS)


@pytest.fixture
def system() -> Iterator[Launcher]:
    """All five services up and ready, on a private port and namespace."""
    with make_launcher() as launcher:
        launcher.wait_ready(60)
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
