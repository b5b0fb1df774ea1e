"""A user's own objects: catalogue and correspondence files given as files or folders, the
controller's options that would do nothing with --connect refused, and the oracle saying, once
per object, that it has no correspondence for one in view."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from aba.cli.main import app
from aba_domain.catalog import load_catalog
from aba_domain.user_files import user_files
from aba_proto import FeedbackRequest
from services.expert.gateway import Gateway
from services.expert.oracle import OracleExpert, load_correspondences

from ..conftest import ROOT

EXAMPLE = ROOT / "docs" / "examples" / "screwdriver"


def test_a_folder_stands_for_its_toml_and_yaml_files(tmp_path: Path) -> None:
    (tmp_path / "b.yaml").write_text("{}\n")
    (tmp_path / "a.toml").write_text("")
    (tmp_path / "README.md").write_text("not a catalogue")
    assert user_files([tmp_path, EXAMPLE / "catalog.toml"]) == [tmp_path / "a.toml", tmp_path / "b.yaml",
                                                                 EXAMPLE / "catalog.toml"]
    folder = tmp_path / "catalog"
    folder.mkdir()
    (folder / "mine.toml").write_text((EXAMPLE / "catalog.toml").read_text())
    assert load_catalog([folder]).condition("screwdriver", "object-in-cup").object == "screwdriver"
    expert = tmp_path / "expert"
    expert.mkdir()
    (expert / "mine.toml").write_text((EXAMPLE / "expert.toml").read_text())
    assert load_correspondences([expert]).objects["screwdriver"].corresponds_to == "pen"


@pytest.mark.parametrize("flags", [["--catalog", str(EXAMPLE / "catalog.toml")],
                                   ["--expert-file", str(EXAMPLE / "expert.toml")],
                                   ["--expert-timeout", "120"], ["--matchers", "2"], ["--restart", "never"]])
def test_options_for_the_services_are_refused_with_connect(flags: list[str]) -> None:
    r = CliRunner().invoke(app, ["rollout", "--connect", "tcp/127.0.0.1:9", "--task", "object-in-cup",
                                 "--condition", "screwdriver", *flags])
    said = " ".join(w for w in r.output.split() if w != "│")
    assert r.exit_code == 2 and flags[0] in said and "give them to `aba up` instead" in said, r.output


def test_up_refuses_a_user_file_that_does_not_validate(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[objects.pen]\nmass = 'heavy'\n")
    r = CliRunner().invoke(app, ["up", "--check", "--catalog", str(bad)])
    assert r.exit_code == 2 and "mass" in r.output
    r = CliRunner().invoke(app, ["up", "--check", "--expert-file", str(tmp_path / "missing.toml")])
    assert r.exit_code == 2 and "no such file or folder" in " ".join(r.output.split())


def _question(labels: list[str], episode: str = "e1") -> FeedbackRequest:
    return FeedbackRequest("r1", episode, 3, "object-in-cup", "no-description", labels=labels,
                           images={"front": np.zeros((8, 8, 3), np.uint8)})


def test_the_oracle_says_in_the_reply_and_once_in_the_log_what_it_cannot_describe(
        caplog: pytest.LogCaptureFixture) -> None:
    gateway = Gateway(OracleExpert(load_correspondences()), timeout_s=5.0)
    with caplog.at_level(logging.WARNING, logger="services.expert.oracle"):
        first = gateway.answer(_question(["screwdriver"]))
        again = gateway.answer(_question(["screwdriver"], episode="e2"))
    assert first.text == "pass" and "no correspondence for 'screwdriver'" in first.note and again.note == first.note
    assert sum("screwdriver" in r.getMessage() for r in caplog.records) == 1
    known = Gateway(OracleExpert(load_correspondences([EXAMPLE / "expert.toml"])), timeout_s=5.0)
    reply = known.answer(_question(["screwdriver"]))
    assert reply.text == "match screwdriver with pen" and reply.note == ""
    assert Gateway(timeout_s=5.0).answer(_question(["pen"])).note == ""  # an ID object needs no entry
