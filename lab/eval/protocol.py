"""``aba lab eval``: the paper's evaluation protocol, parallel across processes and resumable.

Every condition × every method × N rollouts, the same seeds (``seed``, ``seed + 1``, …) for every
method. Methods: those of :mod:`aba_domain.methods`; the baselines that say so
(``Method.records_aba_set``) also record ABA's retrieved set at each of their OOD steps, for the
retrieval analysis.

Parallelism: ``workers`` processes, each with its own complete system (its own services on
loopback, its own namespace); the parent hands out rollouts and is the only writer of the records.

Records: ``<out>/records.jsonl``, one JSON object per finished rollout — the
:class:`aba.loop.rollout.EpisodeRecord` fields plus ``key`` (``task/condition/method/seed``), ``group``
(ID | OOD background | OOD object), ``variant`` (the method's registry name; ``method`` and
``backend`` are its family and segmentation backend) and ``worker``. A rollout is
appended once it has finished, as one line, flushed and fsynced; on start the file is read and
every key already there is skipped (a torn last line from a crash is dropped), so an interrupted
evaluation resumes where it stopped and never counts a rollout twice.

A rollout that ended on a service error (reason ``error: …``, e.g. a sim that died: the
infrastructure failed, the policy was not judged) is not a record: it goes to
``<out>/errors.jsonl`` (kept, never lost), is not written to the test ledger, and runs again
when the evaluation is rerun; the run says how many there were and exits non-zero.

Recordings (``--record failures|all``): each worker records its rollout's namespace while the
rollout runs (:class:`aba.tools.episode_recording.EpisodeRecording`) into
``<out>/recordings/<task>-<condition>-<method>-<seed>.mcap``, named in the record's ``recording``.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import queue
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from aba.records import RECORDS_FILE, read_records, repair_records, write_line
from aba_domain import methods
from aba_domain.seeds import ROLLOUT_SPLITS, TEST, get_split, split_of
from aba_runtime.settings import setting, validate

ERRORS_FILE = "errors.jsonl"
#: every test-split rollout ever run, per checkpoint: a test seed is used once per checkpoint
TEST_LEDGER = Path("docs") / "results" / "test-ledger.jsonl"


@dataclass(frozen=True)
class EvalSettings:
    """How a protocol run runs, validated on construction."""

    episodes: int = setting(10, "rollouts per condition and method (the paper: 10)", min=1, max=1000)
    split: str = setting("validation", "seed split: validation (every choice) or test (the report only, once "
                         "per checkpoint)", choices=tuple(ROLLOUT_SPLITS))
    seed: int | None = setting(None, "seed of the first rollout, inside the split (unset: the split's first); "
                               "the same seeds for every method", min=0)
    workers: int = setting(2, "parallel worker processes, each with its own services", min=1, max=16)
    max_minutes: float | None = setting(None, "stop (resumably) after this long", min=0.1)
    lambda_q: float | None = setting(None, "ablation: the matcher's proprioceptive filter radius λ_q (m) "
                                           "(unset: the matcher's)", min=0.001)
    policy_backend: str = setting("aba", "the policy ABA steers: aba (this project's) or lerobot (LeRobot's "
                                  "diffusion policy, served from LeRobot's environment; checkpoints/lerobot/ unless "
                                  "--checkpoints)", choices=("aba", "lerobot"))
    record: str | None = setting(None, "keep an MCAP recording per rollout, <out>/recordings/<task>-<condition>-"
                                 "<method>-<seed>.mcap: failures (the failed ones) or all", choices=("failures", "all"))

    def __post_init__(self) -> None:
        validate(self)
        get_split(self.split).check(self.first_seed, self.episodes)

    @property
    def first_seed(self) -> int:
        return get_split(self.split).start if self.seed is None else self.seed


@dataclass(frozen=True)
class Job:
    """One rollout of the protocol; ``method`` is a registry name (:mod:`aba_domain.methods`)."""

    task: str
    condition: str
    method: str
    seed: int
    group: str

    @property
    def key(self) -> str:
        return f"{self.task}/{self.condition}/{self.method}/{self.seed}"


def condition_group(catalog: Any, task: str, condition: str) -> str:
    """ID | OOD background (an ID object on a new background) | OOD object (a novel object)."""
    c = catalog.condition(condition, task)
    if c.split == "id":
        return "ID"
    id_objects = {x.object for x in catalog.id_conditions(task)}
    return "OOD background" if c.object in id_objects else "OOD object"


def plan_jobs(tasks: Sequence[str], conditions: Sequence[str] | None, method_names: Sequence[str], episodes: int,
              seed: int, catalog_files: Sequence[Path] = ()) -> list[Job]:
    """Every (task, condition, method, seed); ``conditions`` None → all of each task's."""
    from aba_domain.catalog import load_catalog

    cat = load_catalog(list(catalog_files))
    jobs = []
    for task in tasks:
        names = [c.name for c in cat.conditions_for(task)]
        chosen = names if not conditions else [c for c in conditions if c in names]
        for cond in chosen:
            group = condition_group(cat, task, cond)
            for name in method_names:
                jobs += [Job(task, cond, methods.get(name).name, seed + i, group) for i in range(episodes)]
    return jobs


def policy_identity(ckpt_dir: Path) -> dict[str, Any]:
    """Which policy a record ran with: ``{"sha256": first 12 hex digits of the weights' hash,
    "step": training step}`` from the checkpoint's ``config.json`` (empty when it is unreadable).
    Read here rather than with ``services.policy.checkpoint.read_checkpoint_info``, which imports
    torch: the eval worker runs only the light control loop."""
    try:
        cfg = json.loads((Path(ckpt_dir) / "config.json").read_text())
        return {"sha256": str(cfg.get("model_sha256", ""))[:12], "step": int(cfg.get("step", -1))}
    except (OSError, ValueError):
        return {}


RECORDED_LOOP_SETTINGS = ("top_m", "entropy_threshold", "execute", "execute_intervened")  # AbaConfig fields


def _worker(index: int, jobs: mp.Queue, results: mp.Queue, opts: dict[str, Any]) -> None:
    """One worker process: its own system; runs jobs until it gets ``None``. It ends with the
    evaluation's process, however that ends (parent-death signal), and takes its system along."""
    import logging

    from aba_runtime.lifetime import die_with_parent

    die_with_parent(opts["parent_pid"])

    from aba.loop.episode import AbaConfig
    from aba.system import System, SystemOptions
    from aba.tools.episode_recording import EpisodeRecording

    logging.basicConfig(level=logging.WARNING)
    options = SystemOptions(checkpoints=Path(opts["checkpoints"]), catalog=[Path(p) for p in opts["catalog"]],
                            expert_file=[Path(p) for p in opts["expert_file"]], preload=tuple(opts["tasks"]),
                            namespace=f"eval{index}-{os.getpid()}", log_path=Path(opts["out"]) / f"services-{index}.log",
                            lambda_q=opts.get("lambda_q"), policy_python=opts.get("policy_python"))
    try:
        with System(options) as system:
            results.put(("ready", index, None))
            while True:
                job = jobs.get()
                if job is None:
                    break
                config = AbaConfig(**opts["aba"])
                with EpisodeRecording(system.session, system.keys, opts.get("record"), Path(opts["out"]),
                                      job.key) as recording:  # --record: this worker's namespace, this rollout
                    rec = system.episode(job.task, job.condition, job.seed, job.method, config).to_json()
                    if (kept := recording.finish(bool(rec["success"]))) is not None:
                        rec["recording"] = kept
                rec.update(key=job.key, group=job.group, variant=job.method, worker=index,
                           lambda_q=opts.get("lambda_q"), policy=policy_identity(options.checkpoints / job.task),
                           policy_backend=opts.get("policy_backend", "aba"),
                           **{k: getattr(config, k) for k in RECORDED_LOOP_SETTINGS})
                results.put(("done", index, rec))
    except Exception as exc:  # reported to the parent, which stops the run
        results.put(("failed", index, f"{type(exc).__name__}: {exc}"))


INVOCATIONS_FILE = "invocations.jsonl"


def log_invocation(out: Path, t0: float, finished: int, workers: int, lambda_q: float | None,
                    failed: str | None) -> None:
    """Append this run's command line, commit and wall time to ``<out>/invocations.jsonl``."""
    import datetime
    import subprocess

    from aba.system import command_line

    try:
        git = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=10,
                             check=False).stdout.strip()
    except OSError:
        git = ""
    wall = time.monotonic() - t0
    started = datetime.datetime.now(datetime.UTC) - datetime.timedelta(seconds=wall)
    entry = {"command": command_line(), "git": git,
             "started": started.strftime("%Y-%m-%d %H:%M"), "wall_s": round(wall, 1), "rollouts_run": finished,
             "workers": workers, "lambda_q": lambda_q, "cpus": os.cpu_count(), "incomplete": failed or ""}
    with (out / INVOCATIONS_FILE).open("a") as f:
        f.write(json.dumps(entry) + "\n")


def read_invocations(out: Path) -> list[dict[str, Any]]:
    path = out / INVOCATIONS_FILE
    if not path.is_file():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def _build_feature_banks(pending: list[Job]) -> None:
    """The frozen-feature ID banks the pending jobs need, built once here: a worker that built them
    on its first request would hold every request behind it."""
    tasks = sorted({j.task for j in pending if methods.get(j.method).needs_features})
    if tasks:
        from services.matcher.feature_bank import ensure_feature_banks
        from services.matcher.features import FeatureError

        try:
            ensure_feature_banks(tasks)
        except FeatureError as exc:
            raise RuntimeError(str(exc)) from None


def _stop(procs: list, jq: mp.Queue) -> None:
    """End the worker processes (terminate, then kill after 15 s)."""
    for p in procs:
        if p.is_alive():
            p.terminate()
    for p in procs:
        p.join(15)
        if p.is_alive():
            p.kill()
    # the jobs nobody took are still in the pipe: without this the interpreter's exit waits for the
    # queue's feeder thread to flush them to readers that are gone
    jq.cancel_join_thread()


def read_ledger(path: Path) -> set[tuple[str, str]]:
    """(policy sha256 prefix, job key) of every test-split rollout in the ledger at ``path``."""
    if not path.is_file():
        return set()
    out = set()
    for line in path.read_text().splitlines():
        try:
            e = json.loads(line)
            out.add((str(e["policy"]["sha256"]), str(e["key"])))
        except (ValueError, KeyError, TypeError):
            continue  # a torn last line
    return out


def ledger_entry(record: dict[str, Any]) -> dict[str, Any]:
    """A test-split record's line in the test ledger."""
    return {k: record.get(k) for k in ("key", "policy", "success")}


def reconcile_ledger(records: list[dict[str, Any]], ledger: Path) -> int:
    """Append to the ``ledger`` every test-split record it lacks; how many. A run stopped (a signal,
    a kill) between writing a record and its ledger line leaves that seed recorded but not in the
    ledger, and a resumed run skips the record: this adds it before anything runs."""
    have = read_ledger(ledger)
    missing = [r for r in records if r.get("split") == TEST.name
               and (str((r.get("policy") or {}).get("sha256", "")), str(r.get("key"))) not in have]
    if missing:
        ledger.parent.mkdir(parents=True, exist_ok=True)
        with ledger.open("a") as lf:
            for r in missing:
                write_line(lf, ledger_entry(r))
    return len(missing)


def refuse_reused_test_seeds(pending: list[Job], ledger: Path, checkpoints: Path) -> None:
    """A test seed runs once per checkpoint: refuse jobs the ledger has for the same policy."""
    used = read_ledger(ledger)
    again = [j.key for j in pending if split_of(j.seed) == TEST.name
             and (policy_identity(checkpoints / j.task).get("sha256", ""), j.key) in used]
    if again:
        raise RuntimeError(f"{len(again)} test rollouts were already run with these checkpoints ({ledger}), e.g. "
                           f"{again[0]}: the test seeds are used once per checkpoint (tune on --split validation)")


def is_service_error(record: dict[str, Any]) -> bool:
    """Did the rollout end because a service failed (reason ``error: …``), not by the sim's verdict?"""
    return str(record.get("reason", "")).startswith("error")


def _collect(procs: list, rq: mp.Queue, path: Path, done: set[str], total: int, console: Any,
             max_wall_s: float | None, t0: float, ledger: Path) -> tuple[int, str | None]:
    """Append each finished record to ``path`` (one line, flushed and fsynced) as the workers
    report them, and a test-split one to the ``ledger`` → (records written, why the run stopped
    early or None)."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
               TextColumn("ETA"), TimeRemainingColumn())
    finished = errored = 0
    with Progress(*columns, console=console) as bar, path.open("a") as f, \
            (path.parent / ERRORS_FILE).open("a") as ef:
        task = bar.add_task(f"eval ({len(procs)} workers, {len(done)} already done)", total=total)
        while finished + errored < total:
            if max_wall_s is not None and time.monotonic() - t0 > max_wall_s:
                return finished, f"stopped after {max_wall_s:.0f} s (--max-minutes); run again to resume"
            try:
                kind, idx, payload = rq.get(timeout=5.0)
            except queue.Empty:
                if not any(p.is_alive() for p in procs):
                    return finished, "every worker exited"
                continue
            if kind == "failed":
                return finished, f"worker {idx}: {payload}"
            if kind == "done" and is_service_error(payload):  # not judged: kept aside, run again next time
                write_line(ef, payload)
                errored += 1
                bar.advance(task)
                continue
            if kind == "done" and payload["key"] not in done:
                write_line(f, payload)
                if payload.get("split") == TEST.name:  # a stop between the two lines: see reconcile_ledger
                    ledger.parent.mkdir(parents=True, exist_ok=True)
                    with ledger.open("a") as lf:
                        write_line(lf, ledger_entry(payload))
                done.add(payload["key"])
                finished += 1
                bar.advance(task)
    if errored:
        return finished, (f"{errored} rollout(s) ended on a service error (kept in {path.parent / ERRORS_FILE}, "
                          "not counted); rerun to run them again")
    return finished, None


def run_eval(jobs: list[Job], out: Path, settings: EvalSettings | None = None, checkpoints: Path = Path("checkpoints"),
             catalog: Sequence[Path] = (), expert_file: Sequence[Path] = (), console: Any = None,
             loop: dict[str, Any] | None = None, ledger: Path = TEST_LEDGER) -> list[dict[str, Any]]:
    """Run the jobs not yet in ``<out>/records.jsonl``; returns every record of ``jobs``.

    ``settings.lambda_q`` and ``loop`` (``AbaConfig`` fields; unset: their defaults) are ablation
    settings; every record names the loop settings it ran with. Records are keyed by
    task/condition/method/seed, so give each setting its own ``out``. Test-split rollouts are
    refused when the ``ledger`` already has them for the same checkpoint, and appended to it."""
    from aba.system import policy_backend

    settings = settings or EvalSettings()
    lambda_q, workers = settings.lambda_q, settings.workers
    _, policy_python = policy_backend(settings.policy_backend, checkpoints)
    max_wall_s = None if settings.max_minutes is None else settings.max_minutes * 60
    out.mkdir(parents=True, exist_ok=True)
    path = out / RECORDS_FILE
    repair_records(path)
    recorded = read_records(path)
    reconcile_ledger(recorded, ledger)
    done = {r["key"] for r in recorded}
    pending = [j for j in jobs if j.key not in done]
    # interleave so every worker sees a mix of tasks and methods (a better ETA)
    pending.sort(key=lambda j: (j.seed, j.task, j.condition, j.method))
    refuse_reused_test_seeds(pending, ledger, checkpoints)
    _build_feature_banks(pending)
    if pending:
        ctx = mp.get_context("spawn")
        jq: mp.Queue = ctx.Queue()
        rq: mp.Queue = ctx.Queue()
        opts = {"parent_pid": os.getpid(), "checkpoints": str(checkpoints), "catalog": [str(p) for p in catalog],
                "expert_file": [str(p) for p in expert_file],
                # the matchers load a task's ID side only when a method will ask them
                "tasks": sorted({j.task for j in pending if methods.get(j.method).intervenes}),
                "out": str(out), "lambda_q": lambda_q, "aba": dict(loop or {}), "record": settings.record,
                "policy_backend": settings.policy_backend, "policy_python": policy_python}
        n = max(1, min(workers, len(pending)))
        procs = [ctx.Process(target=_worker, args=(i, jq, rq, opts), daemon=True) for i in range(n)]
        for p in procs:
            p.start()
        for j in pending:
            jq.put(j)
        for _ in procs:
            jq.put(None)
        t0 = time.monotonic()
        finished, failed = 0, None
        try:
            finished, failed = _collect(procs, rq, path, done, len(pending), console, max_wall_s, t0, ledger)
        finally:
            _stop(procs, jq)
        log_invocation(out, t0, finished, n, lambda_q, failed)
        if failed:
            raise RuntimeError(f"evaluation incomplete: {failed} (records so far in {path}; rerun to resume)")
    wanted = {j.key for j in jobs}
    return [r for r in read_records(path) if r["key"] in wanted]
