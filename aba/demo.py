"""The main job (``make demo`` → ``aba demo``): Vanilla and ABA side by side on one OOD condition per
task, with the oracle expert, through the real services on loopback.

The conditions are ones where Vanilla fails and ABA succeeds, chosen on **validation** seeds
(``docs/results/validation/``: sweep-trash/mms-bg, a new background, and object-in-cup/pencil, a
new object, Vanilla 0/20 and ABA 20/20 each on seeds 1000–1019 with the checkpoints shipped
before, and again with the shipped ones on seeds 5000–5019, ``demo-conditions/``); the demo's own
episodes use validation seeds too. Next to its own rates it prints the test-seed interval of the same cell
from the committed report (``docs/results/eval/success.csv``, behind RESULTS.md).

Everything it needs ships with the checkpoints (policy, embedding bank, plan bank, OOD
calibration, mask indexes), so a fresh machine generates no data first. It prints one row per
(condition, method) — success and sub-goal rates, feedback requests per episode and per control
step — writes the records to ``<out>/demo.json`` and a GIF of the first ABA episode of each
condition with the OOD flag, the expert's text and the retrieved ID frame drawn on it.
"""

from __future__ import annotations

import csv
import json
import time
from dataclasses import asdict
from pathlib import Path

from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from aba.loop.episode import AbaConfig, EpisodeRecord, summarise
from aba.system import System, SystemOptions
from aba.video import AnnotatedVideo
from aba_runtime.images import write_gif

DEMO_CONDITIONS = (("sweep-trash", "mms-bg"), ("object-in-cup", "pencil"))
DEMO_METHODS = ("vanilla", "aba")
SUCCESS_TABLE = Path("docs") / "results" / "eval" / "success.csv"


def reported_intervals(path: Path = SUCCESS_TABLE) -> dict[tuple[str, str, str], str]:
    """(task, condition, method) → "k/n, p % [lo–hi]" from the report's success table ({} without it)."""
    if not path.is_file():
        return {}
    out = {}
    with path.open() as f:
        for row in csv.DictReader(f):
            out[(row["task"], row["condition"], row["variant"])] = (
                f"{row['successes']}/{row['n']}, {float(row['rate_pct']):.0f} % "
                f"[{float(row['ci_low_pct']):.0f}–{float(row['ci_high_pct']):.0f}]")
    return out


def run_demo(episodes: int = 5, seed: int = 1000, out: Path = Path("runs") / "demo",
             checkpoints: Path = Path("checkpoints"), conditions: tuple[tuple[str, str], ...] = DEMO_CONDITIONS,
             console: Console | None = None) -> dict:
    """Run the demo; returns the JSON document it writes."""
    console = console or Console(highlight=False)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    tasks = tuple(dict.fromkeys(t for t, _ in conditions))
    options = SystemOptions(checkpoints=checkpoints, preload=tasks, log_path=out / "services.log")
    results: dict[tuple[str, str, str], list[EpisodeRecord]] = {}
    gifs: list[str] = []
    config = AbaConfig()
    console.print(f"starting the services (logs: {options.log_path}) …")
    with System(options) as system, Progress(console=console) as bar:
        job = bar.add_task("episodes", total=len(conditions) * len(DEMO_METHODS) * episodes)
        for task, condition in conditions:
            for method in DEMO_METHODS:
                recs = []
                for i in range(episodes):
                    video = AnnotatedVideo(checkpoints / task, task, condition, method) if (
                        method == "aba" and i == 0) else None
                    frames: list = []
                    rec = system.episode(task, condition, seed + i, method, config,
                                         on_obs=(lambda o, v=video, f=frames: f.append(v.frame(o))) if video else None,
                                         on_chunk=video.update if video else None)
                    recs.append(rec)
                    if video is not None and frames:
                        gifs.append(str(write_gif(frames, out / f"aba-{task}-{condition}.gif")))
                    bar.advance(job)
                results[(task, condition, method)] = recs
    table = Table(title=f"Vanilla vs ABA, {episodes} episodes each (seeds {seed}…{seed + episodes - 1}), oracle expert")
    for col in ("task", "condition", "method", "success", "RESULTS.md (test seeds)", "sub-goals",
                "feedback / episode", "feedback / step"):
        table.add_column(col)
    reported = reported_intervals()
    rows = []
    for (task, condition, method), recs in results.items():
        s = summarise(recs)
        sub = " ".join(f"{k} {v:.0%}" for k, v in s.subgoal_rates.items())
        fb = f"{s.mean_feedback_requests:.1f}" if method == "aba" else "—"
        fbs = f"{s.feedback_per_step:.1%}" if method == "aba" else "—"
        table.add_row(task, condition, method, f"{s.success_rate:.0%}", reported.get((task, condition, method), "—"),
                      sub, fb, fbs)
        rows.append({"task": task, "condition": condition, "method": method, "summary": asdict(s),
                     "episodes": [r.to_json() for r in recs]})
    console.print(table)
    for (task, condition, method), recs in results.items():
        if method == "aba":
            said = sorted({d["text"].replace("\n", "; ") for r in recs for d in r.descriptions})
            console.print(f"expert said on {task}/{condition}: {said}")
    doc = {"command": "aba demo", "episodes": episodes, "seed": seed, "config": asdict(config), "results": rows,
           "gifs": gifs, "wall_s": round(time.monotonic() - t0, 1)}
    (out / "demo.json").write_text(json.dumps(doc, indent=1))
    console.print(f"records: {out / 'demo.json'}; GIFs: {', '.join(gifs)}; {doc['wall_s']:.0f} s")
    return doc
