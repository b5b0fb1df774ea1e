"""The documents a newcomer reads: every link and repository path in README.md and docs/*.md
exists; the README stays short; its generated blocks (results, layout) are current."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from aba_lab.report.readme import render, stale

from ..conftest import ROOT

PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
CODE = re.compile(r"`([^`\s]+)`")
#: a code span naming a file or folder of the repository starts with one of these
TOP = ("proto/", "runtime/", "domain/", "services/", "aba/", "lab/", "tests/", "docs/", "deploy/", "checkpoints/",
       ".ci/", "compose.yaml", "Dockerfile", "Makefile", "pyproject.toml", "README.md", "RESULTS.md",
       "BENCHMARKS.md", "RELIABILITY.md")


def missing(page: Path, root: Path = ROOT) -> list[str]:
    """The links (relative to the page) and repository paths (relative to the root) it names that
    do not exist."""
    text = page.read_text()
    out = []
    for target in LINK.findall(text):
        if re.match(r"^[a-z]+:", target) or target.startswith("#"):
            continue  # a URL, or an anchor on the page
        path = target.split("#", 1)[0]
        if path and not (page.parent / path).exists():
            out.append(f"{page.relative_to(root)}: link {target}")
    for span in CODE.findall(text):
        name = span.rstrip(".,;:")
        named = name.startswith(TOP) and not re.search(r"[<>*{}$]", name)
        if named and not (root / name.split(":", 1)[0]).exists():
            out.append(f"{page.relative_to(root)}: path {name}")
    return out


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_link_and_path_exists(page: Path) -> None:
    assert missing(page) == []


def test_a_missing_link_or_path_is_found(tmp_path: Path) -> None:
    (tmp_path / "docs").mkdir()
    (tmp_path / "services").mkdir()
    page = tmp_path / "docs" / "p.md"
    page.write_text("[ok](../services) [gone](gone.md) [web](https://x.org) [here](#top)\n"
                    "`services/` `services/nothing.py` `runs/<task>` `lab/*.py`\n")
    assert missing(page, tmp_path) == ["docs/p.md: link gone.md", "docs/p.md: path services/nothing.py"]


def test_the_readme_is_short() -> None:
    assert (ROOT / "README.md").read_text().count("\n") <= 250


def test_the_readmes_generated_blocks_are_current() -> None:
    text = (ROOT / "README.md").read_text()
    assert stale(text, ROOT) == [], "regenerate: aba lab report readme"
    assert stale(render(text, ROOT), ROOT) == []


def test_a_stale_block_is_found() -> None:
    text = (ROOT / "README.md").read_text()
    fresh = render(text, ROOT)
    assert stale(fresh.replace("Task success on the **test** seeds", "Task success on the seeds"), ROOT) == ["results"]
    doubled = re.sub(r"(\| `proto/` .*\| )([\d,]+)( \|)", lambda m: m.group(1) + "9,999,999" + m.group(3), fresh)
    assert stale(doubled, ROOT) == ["layout"]


def test_the_results_block_carries_the_headline_table() -> None:
    """The block holds RESULTS.md's per-group table: a header, its rule and a row per task and group."""
    from aba_lab.report.readme import results_block

    rows = [ln for ln in results_block(ROOT).splitlines() if ln.startswith("|")]
    assert len(rows) >= 2 + 2 * 3 and set(rows[1]) <= set("|-: "), rows[:3]
    assert any("sweep-trash" in r for r in rows) and any("object-in-cup" in r for r in rows)
