"""compose.yaml and the Dockerfile: the files' consistency (tests/integration/test_compose.py runs
them on a real engine where podman is installed)."""

from __future__ import annotations

import re
import shutil
import subprocess
import tomllib

import pytest
import yaml

from aba_proto import SERVICES

from ..conftest import ROOT


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((ROOT / "compose.yaml").read_text())


def test_one_container_per_service_plus_the_router(compose: dict) -> None:
    assert set(compose["services"]) == {"zenohd", *SERVICES}
    assert compose["services"]["zenohd"]["image"] == "${ABA_ZENOHD_IMAGE:-eclipse/zenoh:1.10.2}"


def test_router_config_listens_where_services_connect(compose: dict) -> None:
    router = compose["services"]["zenohd"]
    (vol,) = router["volumes"]
    host_path, container_path = vol.split(":")[:2]
    assert (ROOT / host_path).is_file()
    assert router["command"] == ["-c", container_path]
    conf = (ROOT / host_path).read_text()
    port = re.search(r'"tls/\[::\]:(\d+)"', conf).group(1)  # TLS only
    assert re.search(r"multicast:\s*\{\s*enabled:\s*false", conf)
    assert router["ports"] == [f"127.0.0.1:${{ABA_ZENOH_PORT:-{port}}}:{port}"], "publish on the host's loopback only"
    for name in SERVICES:
        cmd = compose["services"][name]["command"]
        assert cmd[:3] == ["python", "-m", f"services.{name}"]
        assert cmd[cmd.index("--connect") + 1] == f"tls/zenohd:{port}"
        assert "zenohd" in compose["services"][name]["depends_on"]
        env, given = compose["services"][name]["environment"], set(compose["services"][name]["secrets"])
        for var in ("ABA_ZENOH_CREDENTIALS", "ABA_ZENOH_TLS_CA"):  # each a secret the container is given
            assert env[var].startswith("/run/secrets/") and env[var].removeprefix("/run/secrets/") in given, (name, var)


def test_each_service_has_the_image_of_its_extras(compose: dict) -> None:
    """One Dockerfile, three images: each service's build installs the extras its image carries
    (what tests/integration/test_slim_services runs each service on), none of them torch."""
    from ..integration.test_slim_services import IMAGE_EXTRAS

    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    for name in SERVICES:
        build = compose["services"][name]["build"]
        assert (ROOT / build["context"] / build["dockerfile"]).is_file()
        wanted = set(build["args"]["EXTRAS"].split())
        assert wanted == IMAGE_EXTRAS[name] and "torch" not in wanted and wanted <= set(extras), name
        assert compose["services"][name]["image"] == {"sim": "localhost/aba:sim", "policy": "localhost/aba:policy"}.get(
            name, "localhost/aba:slim")
        assert "${ABA_CHECKPOINTS:-./checkpoints}:/app/checkpoints:ro" in compose["services"][name]["volumes"] or \
            name == "sim"
    dockerfile = (ROOT / "Dockerfile").read_text()
    packages = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    folders = {p.split(".")[0] for p in packages["packages"]}
    folders = {packages["package-dir"].get(f, f) for f in folders}  # aba_runtime is runtime/, ...
    for folder in sorted(folders):  # every package the image's `pip install .` builds is in the image
        assert f"COPY {folder} ./{folder}" in dockerfile, folder
    ignored = (ROOT / ".dockerignore").read_text().split()
    assert {".venv/", "secrets/", "data/", ".git/"} <= set(ignored), "the build context leaves these out"


def test_matcher_scales_out_with_unique_worker_ids(compose: dict) -> None:
    matcher = compose["services"]["matcher"]
    assert matcher["deploy"]["replicas"] >= 2
    assert "--id" not in matcher["command"], "replicas must derive distinct ids"
    for name in set(SERVICES) - {"matcher"}:
        assert "--id" in compose["services"][name]["command"]


def test_service_commands_parse(compose: dict) -> None:
    """Every container's flags are accepted by the real entry point's parser (the common flags and
    the service's own)."""
    import importlib

    from aba_runtime.process import service_arg_parser

    for name in SERVICES:
        parser = service_arg_parser(name, "")
        importlib.import_module(f"services.{name}.service").add_args(parser)
        args = parser.parse_args(compose["services"][name]["command"][3:])
        assert args.namespace == "sim0"


@pytest.mark.skipif(shutil.which("docker-compose") is None, reason="Debian's docker-compose is not installed")
def test_docker_compose_config_validates() -> None:
    res = subprocess.run(["docker-compose", "-f", str(ROOT / "compose.yaml"), "config", "-q"], capture_output=True,
                         text=True, timeout=60, cwd=ROOT)
    assert res.returncode == 0, res.stderr
