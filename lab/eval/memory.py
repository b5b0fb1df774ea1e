"""``aba lab eval --expert-memory``: how often the person is asked when the gateway remembers, and how
often its proposals name the ID object the oracle's file names.

For each chosen condition, ABA runs a *sequence* of N consecutive episodes (seeds ``seed`` …
``seed + N − 1``) twice, with the oracle in its confirm-proposals mode (it accepts a proposal
only when it matches its correspondence file):

* arm ``memory``: the gateway keeps a correspondence memory in ``<out>/memory.sqlite``, so from
  the second episode on a remembered object is answered from memory;
* arm ``no-memory``: the same episodes with nothing remembered (the baseline for success, and a
  proposal at every episode's first question).

Each arm is one system (its own services); its sequences run one after the other, episodes in
seed order. Records: ``<out>/records.jsonl``, one line per episode, the
:class:`aba.loop.episode.EpisodeRecord` fields plus ``key`` (``arm/task/condition/seed``), ``arm``
and ``index`` (the episode's place in its sequence, 0 first); a sequence is written when it has
finished, so a rerun skips finished sequences and reruns an unfinished one whole (the memory
arm's file stays: what the gateway remembered persists, as it does for a person). The summary
(:func:`write_summary`, ``<out>/SUMMARY.md``) is generated from the records alone.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from aba.loop.episode import AbaConfig
from aba.records import RECORDS_FILE, read_records, repair_records
from aba_domain.catalog import load_catalog
from aba_domain.seeds import VALIDATION
from aba_lab.eval.protocol import read_invocations

ARMS = ("memory", "no-memory")
MEMORY_FILE = "memory.sqlite"
SUMMARY_FILE = "SUMMARY.md"
#: the targets: requests per episode after the first, with memory
REQUESTS_AFTER_FIRST_MAX = 0.5
#: the share of the OOD objects for which the proposal names the oracle's ID object, at least
PROPOSAL_SHARE_MIN = 7 / 8


@dataclass(frozen=True)
class MemorySequence:
    """One arm's run of ``episodes`` consecutive episodes of a condition."""

    arm: str
    task: str
    condition: str
    seed: int
    episodes: int

    def key(self, seed: int) -> str:
        return f"{self.arm}/{self.task}/{self.condition}/{seed}"

    @property
    def keys(self) -> list[str]:
        return [self.key(self.seed + i) for i in range(self.episodes)]


def plan(tasks: Sequence[str], conditions: Sequence[str] | None, episodes: int, seed: int,
         catalog: Sequence[Path] = ()) -> list[MemorySequence]:
    """Both arms of every chosen condition (default: every OOD condition of each task)."""
    VALIDATION.check(seed, episodes)
    cat = load_catalog(list(catalog))
    out = []
    for arm in ARMS:
        for task in tasks:
            for c in cat.conditions_for(task):
                if (conditions and c.name in conditions) or (not conditions and c.split == "ood"):
                    out.append(MemorySequence(arm, task, c.name, seed, episodes))
    return out


def run(sequences: list[MemorySequence], out: Path, checkpoints: Path = Path("checkpoints"),
        catalog: Sequence[Path] = (), expert_file: Sequence[Path] = (), console: Any = None,
        policy_python: str | None = None) -> list[dict[str, Any]]:
    """Run the sequences not yet complete in ``<out>/records.jsonl``; every record of ``sequences``
    (``policy_python``: the policy service's interpreter, :func:`aba.system.policy_backend`)."""
    from aba.records import write_line
    from aba.system import System, SystemOptions

    out.mkdir(parents=True, exist_ok=True)
    path = out / RECORDS_FILE
    repair_records(path)
    done = {r["key"] for r in read_records(path)}
    memory = out / MEMORY_FILE
    if memory.exists() and not any(k.startswith("memory/") for k in done):
        raise RuntimeError(f"{memory} exists but {path} has no memory-arm record: it would start the sequences "
                           "with a memory they did not build; remove it or choose another --out")
    for arm in ARMS:
        todo = [s for s in sequences if s.arm == arm and not set(s.keys) <= done]
        if not todo:
            continue
        args = ["--confirm-proposals", *(["--memory", str(memory)] if arm == "memory" else ["--no-memory"])]
        options = SystemOptions(checkpoints=checkpoints, catalog=list(catalog), expert_file=list(expert_file),
                                preload=tuple(sorted({s.task for s in todo})), namespace=f"memeval-{arm}",
                                log_path=out / f"services-{arm}.log", expert_args=args, policy_python=policy_python)
        with System(options) as system:
            for s in todo:
                rows = []
                for i in range(s.episodes):
                    rec = system.episode(s.task, s.condition, s.seed + i, "aba", AbaConfig()).to_json()
                    rec.update(key=s.key(s.seed + i), arm=s.arm, index=i, variant="aba")
                    rows.append(rec)
                    if console is not None:
                        console.print(f"{s.arm} {s.task}/{s.condition} #{i} seed {s.seed + i}: success={rec['success']} "
                                      f"asked={rec['feedback_requests']} memory={rec['memory_answers']}")
                with path.open("a") as f:
                    for rec in rows:
                        if rec["key"] not in done:
                            write_line(f, rec)
                            done.add(rec["key"])
    wanted = {k for s in sequences for k in s.keys}
    return [r for r in read_records(path) if r["key"] in wanted]


# ----------------------------------------------------------------------------- the summary
def proposal_outcome(record: dict[str, Any], expected: dict[tuple[str, str], str]) -> str | None:
    """The first question's proposal against the oracle's file: ``correct``, ``wrong``, ``none``
    (no proposal) or None (no question went to the expert)."""
    from aba_proto.language import LanguageError, parse

    first = next((d for d in record.get("descriptions", []) if d.get("reason") == "no-description"
                  and d.get("expert") != "memory"), None)
    if first is None:
        return None
    text = first.get("proposal", "")
    if not text:
        return "none"
    try:
        pairs = parse(text).pairs
    except LanguageError:
        return "wrong"
    ood, idl = pairs[0]
    return "correct" if expected.get((record["task"], ood)) == idl else "wrong"


def _object_of(task: str, condition: str, catalog: Any) -> tuple[str, bool]:
    """(object label, whether it is an OOD object) of a condition."""
    c = catalog.condition(condition, task)
    ids = {catalog.objects[x.object].label for x in catalog.id_conditions(task)}
    label = catalog.objects[c.object].label
    return label, label not in ids


def summary_rows(records: list[dict[str, Any]], expected: dict[tuple[str, str], str],
                 catalog: Any) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """(one row per task, condition and arm: the sequence numbers; one row per condition: proposals)."""
    seqs: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for r in records:
        seqs.setdefault((r["task"], r["condition"], r["arm"]), []).append(r)
    rows = []
    for (task, cond, arm), rs in sorted(seqs.items()):
        rs = sorted(rs, key=lambda r: r["index"])
        rest = rs[1:]
        rows.append({"task": task, "condition": cond, "arm": arm, "episodes": len(rs),
                     "success": float(np.mean([r["success"] for r in rs])),
                     "first_requests": int(rs[0]["feedback_requests"]),
                     "rest_requests": float(np.mean([r["feedback_requests"] for r in rest])) if rest else float("nan"),
                     "rest_memory": float(np.mean([r.get("memory_answers", 0) for r in rest])) if rest else float("nan"),
                     "rest_unchanged": float(np.mean([_nothing_added(r) for r in rest])) if rest else float("nan"),
                     "rest_settled": float(np.mean([_settled_answers(r) for r in rest])) if rest else float("nan"),
                     "all_requests": float(np.mean([r["feedback_requests"] for r in rs]))})
    props: dict[tuple[str, str], Counter] = {}
    named: dict[tuple[str, str], Counter] = {}
    for r in records:
        outcome = proposal_outcome(r, expected)
        if outcome is None:
            continue
        key = (r["task"], r["condition"])
        props.setdefault(key, Counter())[outcome] += 1
        first = next(d for d in r["descriptions"] if d.get("reason") == "no-description" and d.get("expert") != "memory")
        named.setdefault(key, Counter())[_named(first.get("proposal", ""))] += 1
    prow = []
    for (task, cond), c in sorted(props.items()):
        label, is_ood = _object_of(task, cond, catalog)
        top, _ = named[(task, cond)].most_common(1)[0]
        prow.append({"task": task, "condition": cond, "object": label, "ood_object": is_ood,
                     "oracle": expected.get((task, label), ""), "questions": sum(c.values()),
                     "correct": c["correct"], "wrong": c["wrong"], "none": c["none"], "most_often": top,
                     "names_oracle": top == expected.get((task, label), "")})
    return rows, prow


def _settled_answers(record: dict[str, Any]) -> int:
    """High-entropy questions of an episode the gateway answered from memory: the expert had
    nothing to add to that description before (a settled entry)."""
    return sum(1 for d in record.get("descriptions", [])
               if d.get("expert") == "memory" and d.get("reason") == "high-entropy")


def _nothing_added(record: dict[str, Any]) -> int:
    """Questions of an episode that went to the expert and changed nothing: the answer was the
    description already in force (or ``pass`` with one in force) — a refinement with nothing to add."""
    current, n = "", 0
    for d in record.get("descriptions", []):
        if d.get("error"):
            continue
        if d.get("expert") != "memory" and current and d["text"] in (current, "pass"):
            n += 1
        if d["text"] != "pass":
            current = d["text"]
    return n


def _named(text: str) -> str:
    """The ID object a proposal names ("" for none)."""
    from aba_proto.language import LanguageError, parse

    if not text:
        return ""
    try:
        return parse(text).pairs[0][1]
    except LanguageError:
        return "?"


def _f(x: float, digits: int = 2) -> str:
    return "–" if x != x else f"{x:.{digits}f}"


def write_summary(out: Path, catalog: Sequence[Path] = (), expert_file: Sequence[Path] = (),
                  command: str = "") -> Path:
    """``<out>/SUMMARY.md`` from ``<out>/records.jsonl`` (every number computed here)."""
    from services.expert.oracle import load_correspondences

    records = [r for r in read_records(out / RECORDS_FILE) if "arm" in r]
    if not records:
        raise RuntimeError(f"no records in {out / RECORDS_FILE}")
    table = load_correspondences(list(expert_file))
    expected = {(e.task, e.label): e.corresponds_to for e in table.objects.values()}
    expected |= {(t, lb): lb for t, labels in table.id_labels.items() for lb in labels}
    rows, prow = summary_rows(records, expected, load_catalog(list(catalog)))
    by = {(r["task"], r["condition"], r["arm"]): r for r in rows}
    lines = ["# Correspondence memory and proposals (generated)", "",
             "Generated by `aba lab report memory` from the `records.jsonl` of `aba lab eval --expert-memory` in this folder; every number is computed "
             "from those records. The oracle ran in its confirm-proposals mode; *requests* are questions that went "
             "to the expert (the person's stand-in), not those the gateway answered from memory. A *settled re-ask* "
             "is a high-entropy question whose description in force the expert, asked the same question before, "
             "had nothing to add to: the gateway answers it from memory with that description.", ""]
    invocations = read_invocations(out)
    if invocations or command:
        lines += ["Commands that produced the records:", ""]
        lines += [f"- `{i['command']}` (commit {i.get('git', '?')}, {i.get('started', '')}, "
                  f"{i.get('wall_s', 0):.0f} s)" for i in invocations]
        if command:
            lines += [f"- summary: `{command}`"]
        lines.append("")
    lines += ["## Requests per episode over a sequence of one condition", "",
              "| task | condition | episodes | arm | success | requests, episode 1 | requests / episode, episodes 2… "
              "| of which the expert had nothing to add | answered from memory / episode, 2… "
              "| of which settled re-asks | requests / episode, all |",
              "|---|---|---:|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['task']} | {r['condition']} | {r['episodes']} | {r['arm']} | {r['success']:.0%} | "
                     f"{r['first_requests']} | {_f(r['rest_requests'])} | {_f(r['rest_unchanged'])} | "
                     f"{_f(r['rest_memory'])} | {_f(r.get('rest_settled', float('nan')))} | "
                     f"{_f(r['all_requests'])} |")
    lines += ["", "Checks (memory arm against the target: requests per episode after the first "
              f"≤ {REQUESTS_AFTER_FIRST_MAX}, success no lower than without memory):", ""]
    for (task, cond, arm), r in sorted(by.items()):
        if arm != "memory" or r["episodes"] < 2:
            continue
        base = by.get((task, cond, "no-memory"))
        ok_req = r["rest_requests"] <= REQUESTS_AFTER_FIRST_MAX
        ok_succ = base is None or r["success"] >= base["success"]
        succ = f"success {r['success']:.0%} vs {base['success']:.0%} without" if base else "no baseline"
        lines.append(f"- {task}/{cond} ({r['episodes']} episodes): requests after the first "
                     f"{r['rest_requests']:.2f} {'✓' if ok_req else '✗ (target missed)'}; {succ} "
                     f"{'✓' if ok_succ else '✗ (lower)'}")
    lines += ["", "## Proposal accuracy against the oracle's correspondences", "",
              "Each episode's first question to the expert (with no description yet) carries the gateway's proposal, "
              "or none when its evidence is weak. *correct*: it pairs the object with the ID object the oracle's "
              "file names.", "",
              "| task | condition | object | oracle's ID object | questions | correct | wrong | no proposal "
              "| most often proposed |", "|---|---|---|---|---:|---:|---:|---:|---|"]
    for p in prow:
        lines.append(f"| {p['task']} | {p['condition']} | {p['object']}{'' if p['ood_object'] else ' (ID)'} | "
                     f"{p['oracle']} | {p['questions']} | {p['correct']} | {p['wrong']} | {p['none']} | "
                     f"{p['most_often'] or 'no proposal'} |")
    objects: dict[tuple[str, str], bool] = {}
    made: dict[tuple[str, str], bool] = {}
    for p in prow:
        if p["ood_object"]:
            key = (p["task"], p["object"])
            objects[key] = objects.get(key, True) and p["names_oracle"]
            made[key] = made.get(key, True) and p["correct"] > p["wrong"]
    n_ok, n_made = sum(objects.values()), sum(made.values())
    need = math.ceil(PROPOSAL_SHARE_MIN * len(objects) - 1e-9)
    lines += ["", f"OOD objects whose most frequent outcome (no proposal counted as one) names the oracle's ID object: "
              f"**{n_ok} of {len(objects)}** (target ≥ {need} of {len(objects)}) {'✓' if n_ok >= need else '✗'}"
              + "".join(f"; {o}: {'✓' if ok else '✗'}" for (_, o), ok in sorted(objects.items())), "",
              f"Counting only the proposals made (more correct than wrong ones; \"no proposal\" is the answer to weak "
              f"evidence, not a wrong guess): {n_made} of {len(made)}"
              + "".join(f"; {o}: {'✓' if ok else '✗'}" for (_, o), ok in sorted(made.items())), ""]
    lines += _memory_lines(out)
    path = out / SUMMARY_FILE
    path.write_text("\n".join(lines))
    (out / "summary.json").write_text(json.dumps({"sequences": rows, "proposals": prow}, indent=1) + "\n")
    return path


def _memory_lines(out: Path) -> list[str]:
    """What the memory arm's gateway remembered at the end (``<out>/memory.sqlite``)."""
    from services.expert.memory import CorrespondenceMemory, MemoryFileError

    if not (out / MEMORY_FILE).is_file():
        return []
    try:
        with CorrespondenceMemory(out / MEMORY_FILE) as mem:
            entries = mem.entries()
    except MemoryFileError as exc:
        return [f"The memory file could not be read: {exc}", ""]
    lines = ["## What the gateway remembered (memory arm, at the end)", "",
             "*settled*: asked again while the modes disagreed, the expert had nothing to add to it.", "",
             "| task | object | description | questions answered from it | settled |", "|---|---|---|---:|---|"]
    lines += [f"| {e.task} | {e.obj} | {e.description.replace(chr(10), '; ')} | {e.uses} | "
              f"{'yes' if e.settled else ''} |" for e in entries]
    return [*lines, ""]
