"""The README's generated blocks, each between ``<!-- generated:NAME -->`` and
``<!-- /generated:NAME -->``: ``results`` (the headline table and checks, copied from RESULTS.md,
itself generated from the test-seed records) and ``layout`` (the layers, their folders and their
size in lines, counted in the tree). ``aba lab report readme`` rewrites them; a test fails when
one is stale."""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path

#: (folder, import name, what it holds), bottom layer first; the lab last
LAYERS = [
    ("proto/", "aba_proto", "the wire: message schemas, codec, key table (KEYS.md), action spaces, language"),
    ("runtime/", "aba_runtime", "Zenoh sessions, the service base, clients and matcher pool, retries, launcher"),
    ("domain/", "aba_domain", "catalogue and conditions, seed splits, methods, replay buffer, ID-side formats"),
    ("services/", "services.*", "sim, policy, detector, matcher, expert: a core each and its Zenoh adapter"),
    ("aba/", "aba", "the ABA loop, a running system, the demo, operator tools, the `aba` command"),
    ("lab/", "aba_lab", "evaluation, generated reports, benchmarks, chaos, release check (never imported "
                        "by the product)"),
]
SOURCE_SUFFIXES = (".py", ".js", ".css", ".html")


def lines_in(folder: Path) -> int:
    """Lines of source (Python and the console's static files) under ``folder``."""
    return sum(p.read_text().count("\n") for p in folder.rglob("*") if p.is_file() and p.suffix in SOURCE_SUFFIXES)


def layout_block(root: Path) -> str:
    rows = ["| layer (bottom first) | imported as | what | lines |", "|---|---|---|---:|"]
    sizes = {folder: lines_in(root / folder) for folder, _, _ in LAYERS}
    rows += [f"| `{folder}` | `{name}` | {what} | {sizes[folder]:,} |" for folder, name, what in LAYERS]
    product = sum(v for k, v in sizes.items() if k != "lab/")
    rows += ["", f"The product (proto, runtime, domain, services, the loop and the CLI): **{product:,} lines**; "
                 f"the lab: **{sizes['lab/']:,} lines**; the tests: {lines_in(root / 'tests'):,} lines."]
    return "\n".join(rows)


def results_block(root: Path) -> str:
    text = (root / "RESULTS.md").read_text()
    rollouts = re.search(r"^- Rollouts: (\d+)", text, re.M)
    seeds = re.search(r"^- Seeds: (\S+)", text, re.M)
    section = text.split("\n## Task success per condition group", 1)[1].split("\n## ", 1)[0]
    table = next((block.splitlines() for block in section.split("\n\n") if block.startswith("|")), [])
    if not table:
        raise ValueError("RESULTS.md: no table under 'Task success per condition group'")
    checks = text.split("\n## Checks\n", 1)[1].split("\n## ", 1)[0]
    verdicts = [ln for ln in checks.splitlines() if ln.startswith("- **")]
    return "\n".join([f"Task success on the **test** seeds ({seeds.group(1) if seeds else '?'}, "
                      f"{rollouts.group(1) if rollouts else '?'} rollouts), pooled per condition group; "
                      "success % [Wilson 95 % CI] (successes/rollouts), from [RESULTS.md](RESULTS.md):", "",
                      *table, "", "Its checks:", "", *verdicts])


BLOCKS: dict[str, Callable[[Path], str]] = {"results": results_block, "layout": layout_block}


#: how far the layout block's line counts may drift from the tree's before the block is stale
LAYOUT_TOLERANCE = 0.05


def stale(readme: str, root: Path) -> list[str]:
    """The generated blocks that need rewriting: ``results`` when it differs at all, ``layout``
    when its text differs or a line count is off by more than :data:`LAYOUT_TOLERANCE`."""
    fresh = render(readme, root)
    out = []
    for name in BLOCKS:
        old, new = _block(readme, name), _block(fresh, name)
        if name == "layout":
            old_n, new_n = _numbers(old), _numbers(new)
            same_text = _NUMBER.sub("#", old) == _NUMBER.sub("#", new) and len(old_n) == len(new_n)
            if same_text and all(abs(a - b) <= LAYOUT_TOLERANCE * b for a, b in zip(old_n, new_n, strict=True)):
                continue
        elif old == new:
            continue
        out.append(name)
    return out


_NUMBER = re.compile(r"\d[\d,]*")


def _numbers(text: str) -> list[int]:
    return [int(m.replace(",", "")) for m in _NUMBER.findall(text)]


def _block(readme: str, name: str) -> str:
    m = re.search(rf"<!-- generated:{name} -->\n(.*?)<!-- /generated:{name} -->", readme, re.S)
    return m.group(1) if m else ""


def render(readme: str, root: Path) -> str:
    """``readme`` with every generated block rewritten from ``root``'s tree and reports."""
    for name, make in BLOCKS.items():
        pattern = re.compile(rf"(<!-- generated:{name} -->\n)(?:.*?\n)?(<!-- /generated:{name} -->)", re.S)
        if not pattern.search(readme):
            raise ValueError(f"README has no generated block {name!r}")
        block = make(root)
        readme = pattern.sub(lambda m, b=block: m.group(1) + b + "\n" + m.group(2), readme)
    return readme
