"""``aba bench footprint``: the memory one system takes, per process, and what one more matcher
worker adds (the footprint targets).

It starts a system under the launcher on 127.0.0.1 (its own port and namespace) with
``--matchers`` workers, runs ``--episodes`` ABA episodes of an OOD condition so that every
worker has served and touched what it serves from, then reads each process's
``/proc/<pid>/smaps_rollup`` and ``status``:

- **RSS**: resident pages, shared ones counted in full in every process that maps them;
- **PSS**: shared pages divided among the processes that map them (the sum over processes is
  the memory the system really takes);
- **USS**: private pages only (``Private_Clean + Private_Dirty``): what that process alone holds,
  so what adding one more worker like it costs;
- **peak RSS** (``VmHWM``).

The controller (this process) is counted too. Megabytes are MiB. Linux only.
"""

from __future__ import annotations

import json
import os
import platform
import time
import uuid
from pathlib import Path
from typing import Any

import typer

#: the footprint targets (MiB)
SYSTEM_TARGET_MB = 2.0 * 1024
POLICY_TARGET_MB = 600.0
EXTRA_WORKER_TARGET_MB = 400.0


def memory_of(pid: int) -> dict[str, float]:
    """``{"rss_mb", "pss_mb", "uss_mb", "peak_rss_mb"}`` of process ``pid`` (MiB), from /proc."""
    kb: dict[str, int] = {}
    for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines()[1:]:
        name, _, rest = line.partition(":")
        parts = rest.split()
        if len(parts) == 2 and parts[1] == "kB":
            kb[name.strip()] = int(parts[0])
    status = Path(f"/proc/{pid}/status").read_text()
    hwm = int(status.split("VmHWM:")[1].split()[0])
    return {"rss_mb": round(kb["Rss"] / 1024, 1), "pss_mb": round(kb["Pss"] / 1024, 1),
            "uss_mb": round((kb.get("Private_Clean", 0) + kb.get("Private_Dirty", 0)) / 1024, 1),
            "peak_rss_mb": round(hwm / 1024, 1)}


def run(checkpoints: Path, task: str, condition: str, matchers: int, episodes: int, seed: int) -> dict[str, Any]:
    """Run the benchmark (see the module docstring); the JSON document."""
    from aba.loop.rollout import run_episode
    from aba.system import command_line
    from aba_domain.seeds import split_of
    from aba_lab.report.provenance import git_output
    from aba_runtime.launcher import Launcher
    from aba_runtime.pool import MatcherPool
    from aba_runtime.supervision import default_specs
    from aba_runtime.transport import client_config, free_port, open_session

    extra = {"policy": ["--checkpoints", str(checkpoints)], "detector": ["--checkpoints", str(checkpoints)],
             "matcher": ["--checkpoints", str(checkpoints), "--preload", task]}
    launcher = Launcher(namespace=f"bench{uuid.uuid4().hex[:8]}", port=free_port(), specs=default_specs(matchers, extra))
    rows: list[dict[str, Any]] = []
    with launcher:
        launcher.wait_ready(240)
        session = open_session(client_config(launcher.endpoint))
        pool = MatcherPool(session, launcher.keys)
        try:
            pool.wait_for(matchers, timeout=120)
            records = [run_episode(session, launcher.keys, task, condition, seed + i, "aba", pool=pool, timeout=60)
                       for i in range(episodes)]
            time.sleep(1.0)
            served = pool.accounting()["answered_by"]
            for spec in launcher.specs:
                proc = launcher.procs[spec.instance_id]
                rows.append({"service": spec.service, "instance": spec.instance_id, "pid": proc.pid,
                             **memory_of(proc.pid), **({"served": served.get(spec.instance_id, 0)}
                                                       if spec.service == "matcher" else {})})
            rows.append({"service": "controller", "instance": "this process", "pid": os.getpid(),
                         **memory_of(os.getpid())})
        finally:
            pool.close()
            session.close()
    workers = [r for r in rows if r["service"] == "matcher"]
    extra_worker = max(w["uss_mb"] for w in workers[1:]) if len(workers) > 1 else None
    system_pss = sum(r["pss_mb"] for r in rows)
    one_worker_system = system_pss - sum(w["uss_mb"] for w in workers[1:])
    # the RSS sum counts every shared page once per process that maps it: an upper bound
    one_worker_rss = sum(r["rss_mb"] for r in rows) - sum(w["rss_mb"] for w in workers[1:])
    policy_rss = max(r["rss_mb"] for r in rows if r["service"] == "policy")
    checks = {"one system (one matcher worker) PSS <= 2.0 GiB": one_worker_system <= SYSTEM_TARGET_MB,
              "one system (one matcher worker) RSS summed over processes <= 2.0 GiB": one_worker_rss <= SYSTEM_TARGET_MB,
              "the policy process RSS <= 600 MiB": policy_rss <= POLICY_TARGET_MB}
    if extra_worker is not None:
        checks["each extra matcher worker (its private memory) <= 400 MiB"] = extra_worker <= EXTRA_WORKER_TARGET_MB
    return {
        "what": "memory per process of one system after ABA episodes (MiB): RSS, PSS (shared pages divided), "
                "USS (private pages), peak RSS; see lab/bench/footprint.py",
        "command": command_line(), "machine": platform.machine(), "cpus": os.cpu_count(),
        "commit": git_output(["rev-parse", "--short", "HEAD"], Path(__file__).resolve().parent) or "",
        "task": task, "condition": condition, "seeds": [seed, seed + episodes - 1],
        "split": split_of(seed), "episodes": [{"seed": r.seed, "success": r.success, "steps": r.steps,
                                               "interventions": r.interventions} for r in records],
        "processes": rows,
        "total": {"rss_mb": round(sum(r["rss_mb"] for r in rows), 1), "pss_mb": round(system_pss, 1)},
        "one_worker_system_pss_mb": round(one_worker_system, 1), "one_worker_system_rss_mb": round(one_worker_rss, 1),
        "extra_matcher_worker_mb": extra_worker,
        "checks": checks,
    }


def command(
    checkpoints: Path = typer.Option(Path("checkpoints"), help="policy checkpoints (one folder per task)"),
    task: str = typer.Option("object-in-cup", help="task of the episodes"),
    condition: str = typer.Option("pencil", help="an OOD condition (so the matcher workers serve)"),
    matchers: int = typer.Option(2, min=1, max=16, help="matcher workers (2 or more: the extra one is measured)"),
    episodes: int = typer.Option(2, min=1, max=100, help="ABA episodes before measuring"),
    seed: int = typer.Option(5100, min=0, help="seed of the first episode (validation split by default)"),
    out: Path | None = typer.Option(None, help="also write the JSON document here"),
) -> None:
    """Memory of one system per process (RSS, PSS, private) and of one more matcher worker (prints JSON)."""
    if not Path("/proc/self/smaps_rollup").is_file():
        typer.echo("error: aba bench footprint reads /proc/<pid>/smaps_rollup (Linux 4.14 or later)", err=True)
        raise typer.Exit(1)
    doc = run(checkpoints, task, condition, matchers, episodes, seed)
    text = json.dumps(doc, indent=2)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text + "\n")
    typer.echo(text)
