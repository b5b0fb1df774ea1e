"""The sim CLI commands: output files, and clear errors for bad names."""

from __future__ import annotations

from pathlib import Path

import imageio.v2 as imageio
import pytest
import typer
from typer.testing import CliRunner


@pytest.fixture(scope="module")
def app() -> typer.Typer:
    """The real `aba` CLI: `collect` at the top, the pictures under `lab`."""
    from aba.cli.main import app

    return app


def test_render_png(app: typer.Typer, tmp_path: Path) -> None:
    out = tmp_path / "r.png"
    res = CliRunner().invoke(app, ["lab", "render", "--task", "object-in-cup", "--condition", "marker", "--out", str(out), "--size", "64"])
    assert res.exit_code == 0, res.output
    img = imageio.imread(out)
    assert img.shape[1] == 128 and img.shape[0] > 128  # two cameras side by side, RGB over segmentation


@pytest.mark.parametrize("argv", [
    ["lab", "render", "--task", "cooking", "--condition", "pen"],
    ["lab", "render", "--task", "object-in-cup", "--condition", "paper"],
    ["lab", "demo-video", "--task", "sweep-trash", "--condition", "banana"],
    ["collect", "--task", "juggling"],
    ["collect", "--task", "sweep-trash", "--episodes", "0"],
])
def test_bad_names_exit_2(app: typer.Typer, argv: list[str], tmp_path: Path) -> None:
    res = CliRunner().invoke(app, [*argv, "--out", str(tmp_path / "x")])
    assert res.exit_code == 2, res.output
    assert "valid" in res.output or "must be" in res.output


def test_bad_catalog_file_exit_2(app: typer.Typer, tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[objects.pen]\nmass = 'heavy'\n")
    res = CliRunner().invoke(app, ["lab", "render", "--task", "object-in-cup", "--condition", "pen", "--catalog", str(bad)])
    assert res.exit_code == 2
    assert "mass" in res.output
