"""requirements.lock pins every package the project's install needs, once each."""

from __future__ import annotations

import re
import tomllib

from ..conftest import ROOT


def _pins() -> dict[str, str]:
    pins: dict[str, str] = {}
    for line in (ROOT / "requirements.lock").read_text().splitlines():
        if not line or line.startswith("#"):
            continue
        name, sep, version = line.partition("==")
        assert sep and version, f"requirements.lock: {line!r} is not name==version"
        key = re.sub(r"[-_.]+", "-", name).lower()
        assert key not in pins, f"requirements.lock pins {name} twice"
        pins[key] = version
    return pins


def test_every_dependency_of_the_project_is_pinned() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    extras = project["optional-dependencies"]
    wanted = [d for d in [*project["dependencies"], *(d for e in extras.values() for d in e)]
              if not d.startswith(project["name"])]  # the dev extra names the others
    assert set(extras) >= {"serve", "torch", "tools", "dev"}
    names = {re.sub(r"[-_.]+", "-", re.split(r"[<>=!~\[; ]", d, maxsplit=1)[0]).lower() for d in wanted}
    pins = _pins()
    assert sorted(names - set(pins)) == [], "run `make lock`: pyproject.toml names packages the lock lacks"
    assert "torch" in pins and "eclipse-zenoh" in pins
