"""``aba bench stack``: the same closed loop three ways, side by side in one run.

(a) **inproc**: every service's core in one process, no Zenoh (:mod:`.inproc`), run in a child
    process of its own so that its CPU time and peak memory are its own;
(b) **hub**: the services as processes on the embedded hub (``aba up``'s default);
(c) **zenohd**: the same services through ``zenohd`` 1.10.2 with ``deploy/zenohd.json5`` (TLS,
    authentication, access control), where the binary is built (skipped, saying so, where not).

Each runs the same episodes (ABA on one nominal ID and one OOD condition, the same validation
seeds), timed per stage in the controller (:mod:`.timing`). The sim and the policy are
deterministic for a seed, so the modes execute the same chunks; ``paired`` says whether they did.

What a user feels is the control rate (control steps per second of chunk time): the targets are
the distributed loop's control rate ≥ 0.95 × the in-process twin's, nominal and OOD, and the
transport of a whole chunk (each call's round trip minus the service's own time, its server
timing: :mod:`aba_proto.timing`) at p99 ≤ 10 % of the same chunk's time in process.
Reported per mode besides: per-chunk latency p50/p99 by stage, CPU seconds per control step and
peak RSS of every process. ``--low-latency`` holds the CPUs out of deep idle for the whole run
(:mod:`aba_runtime.latency`).
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import subprocess
import sys
import tempfile
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import typer

from aba_lab.bench.aba.machine import process_cpu_s as cpu_s
from aba_lab.bench.footprint import memory_of
from aba_lab.bench.stack.timing import STAGES, Chunk, ChunkLog
from aba_lab.bench.stack.timing import pct as _pct


def _episode(session: Any, keys: Any, ep: dict, log: ChunkLog, pool: Any, clients: Any) -> dict:
    """One episode of the plan, timed into ``log``; its outcome."""
    from aba.loop.rollout import run_episode

    rec = run_episode(session, keys, ep["task"], ep["condition"], ep["seed"], ep["method"], timeout=60,
                      pool=log.wrap(pool), clients=log.factory(clients))
    return {**ep, "success": rec.success, "steps": rec.steps, "reason": rec.reason, "interventions": rec.interventions}


class _Mode:
    """One way of running the loop: ``episode(ep)`` runs one episode of the plan; afterwards
    ``result()`` has the episodes, their timed chunks, CPU seconds per step and peak RSS."""

    def __init__(self) -> None:
        self.log, self.episodes = ChunkLog(), []
        self.cpu: dict[str, float] = {}
        self.peak: dict[str, float] = {}

    def result(self) -> dict[str, Any]:
        steps = sum(e["steps"] for e in self.episodes)
        return {"episodes": self.episodes, "chunks": [c.__dict__ for c in self.log.chunks],
                "stages": self.log.summary(),
                "cpu_s_per_step": {k: round(v / max(steps, 1), 5) for k, v in self.cpu.items()},
                "peak_rss_mb": self.peak}


class _InProcess(_Mode):
    """Mode (a) in a child process of its own (its CPU and memory are then its own), one
    episode per request line (see :func:`_serve_inproc`)."""

    def __init__(self, checkpoints: Path, tasks: list[str]) -> None:
        super().__init__()
        self.proc = subprocess.Popen([sys.executable, "-m", "aba_lab.bench.stack.command", str(checkpoints), *tasks],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                     env={**os.environ, "OMP_WAIT_POLICY": "PASSIVE"})
        self._ask(None)  # ready

    def _ask(self, ep: dict | None) -> dict:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(json.dumps(ep) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"the in-process twin ended (exit {self.proc.wait(30)}); see its stderr above")
        return json.loads(line)

    def episode(self, ep: dict, counted: bool = True) -> None:
        got = self._ask(ep)
        if counted:
            self.episodes.append(got["episode"])
            self.log.chunks += [Chunk(**c) for c in got["chunks"]]
            self.cpu["everything (one process)"] = self.cpu.get("everything (one process)", 0.0) + got["cpu_s"]

    def close(self) -> None:
        if self.proc.poll() is None:
            self.peak["everything (one process)"] = memory_of(self.proc.pid)["peak_rss_mb"]
            self.proc.stdin.close()  # type: ignore[union-attr]
            self.proc.wait(60)


def _serve_inproc(checkpoints: Path, tasks: list[str]) -> None:
    """The child's side: build the in-process system, then one episode per stdin line → one JSON line."""
    from aba_lab.bench.stack.inproc import InProcessSystem
    from aba_proto import Keys

    system = InProcessSystem(checkpoints, preload=tuple(tasks))
    sys.stdout.write(json.dumps({"ready": True}) + "\n")
    sys.stdout.flush()
    sys.stdin.readline()
    try:
        for line in sys.stdin:
            ep, log, c0 = json.loads(line), ChunkLog(), cpu_s(os.getpid())
            done = _episode(None, Keys(), ep, log, system.pool, system.clients)
            sys.stdout.write(json.dumps({"episode": done, "chunks": [c.__dict__ for c in log.chunks],
                                         "cpu_s": cpu_s(os.getpid()) - c0}) + "\n")
            sys.stdout.flush()
    finally:
        system.close()


class _Distributed(_Mode):
    """Mode (b) (``router`` None: the embedded hub) or (c) (a zenohd endpoint, with ``secrets``)."""

    def __init__(self, stack: contextlib.ExitStack, checkpoints: Path, tasks: list[str], router: str | None = None,
                 secrets: Path | None = None, router_pid: int | None = None) -> None:
        from aba.loop.rollout import zenoh_clients
        from aba_runtime.launcher import Launcher
        from aba_runtime.pool import MatcherPool
        from aba_runtime.retry import Retrier
        from aba_runtime.supervision import default_specs
        from aba_runtime.transport import client_config, free_port, load_credentials, open_session

        super().__init__()
        ca = str(secrets / "ca.pem") if secrets else None
        extra = {"policy": ["--checkpoints", str(checkpoints)], "detector": ["--checkpoints", str(checkpoints)],
                 "matcher": ["--checkpoints", str(checkpoints), *[a for t in tasks for a in ("--preload", t)]]}
        launcher = stack.enter_context(Launcher(namespace=f"bench{uuid.uuid4().hex[:8]}", port=free_port(),
                                                specs=default_specs(1, extra), router=router, credentials=secrets,
                                                tls_ca=ca))
        launcher.wait_ready(240)
        if router is None:  # as ``aba rollout`` does (aba.system.System): the hub's own session
            self.session = launcher.session
        else:
            creds = load_credentials(secrets / "brain") if secrets else None
            self.session = open_session(client_config(launcher.endpoint, credentials=creds, tls_ca=ca))
            stack.callback(self.session.close)
        self.pool = MatcherPool(self.session, launcher.keys)
        stack.callback(self.pool.close)
        self.pool.wait_for(1, timeout=60)
        self.endpoint = launcher.endpoint
        self.keys, self.clients = launcher.keys, zenoh_clients(self.session, launcher.keys, 60.0, Retrier())
        self.pids = {spec.instance_id: launcher.procs[spec.instance_id].pid for spec in launcher.specs}
        self.pids["controller (this process)"] = os.getpid()
        if router_pid is not None:
            self.pids["zenohd"] = router_pid

    def episode(self, ep: dict, counted: bool = True) -> None:
        c0 = {name: cpu_s(pid) for name, pid in self.pids.items()}
        log = self.log if counted else ChunkLog()
        done = _episode(self.session, self.keys, ep, log, self.pool, self.clients)
        if counted:
            self.episodes.append(done)
            for name, pid in self.pids.items():
                self.cpu[name] = self.cpu.get(name, 0.0) + cpu_s(pid) - c0[name]

    def peaks(self) -> dict[str, float]:
        """Peak RSS (MiB) of every service process (not this one)."""
        return {name: memory_of(pid)["peak_rss_mb"] for name, pid in self.pids.items() if name != "controller (this process)"}

    def close(self) -> None:
        self.peak = self.peaks()


#: the targets: the distributed loop's control rate over the in-process twin's (at least), and
#: a whole chunk's transport at p99 over the same chunk's in-process time (at most)
MIN_CONTROL_RATE_RATIO = 0.95
MAX_TRANSPORT_SHARE_P99 = 0.10


def measured_transport(dist: dict[str, Any]) -> dict[str, Any]:
    """The transport measured in the distributed loop itself (ms): each call's round trip minus the
    service's own time (its server timing), summed per chunk; p50/p99 over all chunks and over
    nominal and OOD chunks, per call by stage, and how many chunks carried no timings (left out)."""
    chunks = [Chunk(**c) for c in dist["chunks"]]
    timed = [c for c in chunks if c.transport_ms is not None]
    out: dict[str, Any] = {"chunks": len(timed), "untimed_chunks": len(chunks) - len(timed)}
    if not timed:
        return out
    out["per_chunk_ms"] = _pcts([c.transport_ms for c in timed])  # type: ignore[misc]
    for kind, sub in (("nominal", [c for c in timed if not c.ood]), ("ood", [c for c in timed if c.ood])):
        if sub:
            out[kind] = _pcts([c.transport_ms for c in sub])  # type: ignore[misc]
            out[f"{kind}_calls_p50"] = float(np.median([c.calls for c in sub]))
    out["per_call_ms"] = {st: {**_pcts(v), "calls": len(v)}
                          for st in STAGES if (v := [c.ms[st] - c.service_ms[st] for c in timed if st in c.ms])}
    return out


def _pcts(values: list[float]) -> dict[str, float]:
    return {"p50": _pct(values, 50), "p99": _pct(values, 99)}


def transport(dist: dict[str, Any], inproc: dict[str, Any]) -> dict[str, Any]:
    """What the distribution costs against the in-process twin: the control-rate ratio per chunk
    kind, and chunk by chunk where both executed the same chunks (``paired``) the measured
    transport's share of the chunk's in-process time (p50/p99), the whole difference per chunk,
    and the services' own time there against the same code in one process."""
    out: dict[str, Any] = {"measured": measured_transport(dist), "control_rate_ratio": {}}
    for kind in ("nominal", "ood"):
        a, b = inproc["stages"].get(kind), dist["stages"].get(kind)
        if a and b and a.get("control_hz") and b.get("control_hz"):
            out["control_rate_ratio"][kind] = round(b["control_hz"] / a["control_hz"], 4)
    ca, cb = inproc["chunks"], [Chunk(**c) for c in dist["chunks"]]
    paired = len(ca) == len(cb) and all(x["steps"] == y.steps and x["ood"] == y.ood for x, y in zip(ca, cb, strict=True))
    out["paired"] = paired
    if paired:
        inproc_ms = [sum(x["ms"].values()) for x in ca]
        shares = [y.transport_ms / t for y, t in zip(cb, inproc_ms, strict=True) if y.transport_ms is not None and t > 0]
        if shares:
            out["transport_share"] = _pcts(shares)
        out["paired_per_chunk_ms"] = _pcts([y.total_ms - t for y, t in zip(cb, inproc_ms, strict=True)])
        own = [sum(y.service_ms.values()) - t for y, t in zip(cb, inproc_ms, strict=True) if y.transport_ms is not None]
        if own:
            out["service_vs_inproc_per_chunk_ms"] = _pcts(own)
    out["targets"] = targets(out)
    return out


def targets(t: dict[str, Any]) -> dict[str, Any]:
    """The two targets of a mode against the in-process twin, each with its value, bound and verdict
    (None where the run could not measure it: no chunks of a kind, or chunks that did not pair)."""
    rates = t.get("control_rate_ratio", {})
    low = min(rates.values()) if {"nominal", "ood"} <= set(rates) else None
    share = t.get("transport_share", {}).get("p99")
    return {"control_rate_ratio": {"value": low, "min": MIN_CONTROL_RATE_RATIO,
                                   "met": None if low is None else low >= MIN_CONTROL_RATE_RATIO},
            "transport_share_p99": {"value": share, "max": MAX_TRANSPORT_SHARE_P99,
                                    "met": None if share is None else share <= MAX_TRANSPORT_SHARE_P99}}


def run(checkpoints: Path, task: str, nominal: str, ood: str, episodes: int, seed: int,
        modes: tuple[str, ...], warmup: bool = True, low_latency: bool = False) -> dict[str, Any]:
    """Run the benchmark (see the module docstring); the JSON document. ``warmup``: one episode
    on each mode first, not counted (off only for a smoke test). ``low_latency``: hold the CPUs
    out of deep idle throughout (:mod:`aba_runtime.latency`; every mode alike)."""
    from aba.credentials import write_credentials, write_tls
    from aba.system import command_line
    from aba_domain.seeds import split_of
    from aba_runtime.latency import CpuLatencyHold
    from aba_runtime.transport import free_port
    from aba_runtime.zenohd import ZENOHD_VERSION, deploy_overrides, find_zenohd, zenohd_argv

    plan = [{"task": task, "condition": cond, "method": "aba", "seed": seed + i}
            for i in range(episodes) for cond in (nominal, ood)]
    doc: dict[str, Any] = {"what": "the closed loop in one process (inproc), as services on the embedded hub (hub) "
                                   "and through zenohd "
                                   f"{ZENOHD_VERSION} with TLS and access control (zenohd), all up at once and "
                                   "their episodes interleaved; see lab/bench/stack/command.py",
                           "command": command_line(), "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                                                                  "loadavg_start": list(os.getloadavg())},
                           "plan": plan, "split": split_of(seed), "low_latency": low_latency, "modes": {}}
    runners: dict[str, _Mode] = {}
    with contextlib.ExitStack() as stack:
        if low_latency:
            stack.enter_context(CpuLatencyHold())
        if "inproc" in modes:
            runners["inproc"] = _InProcess(checkpoints, [task])
            stack.callback(runners["inproc"].close)
        if "hub" in modes:
            runners["hub"] = _Distributed(stack, checkpoints, [task])
            stack.callback(runners["hub"].close)
        if "zenohd" in modes:
            binary = find_zenohd()
            if binary is None:
                doc["modes"]["zenohd"] = {"skipped": f"zenohd {ZENOHD_VERSION} is not built here (.ci/run builds it)"}
            else:
                secrets = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="aba-bench-stack-")))
                write_credentials(secrets)
                write_tls(secrets, ["127.0.0.1"], days=1)
                port = free_port()
                router = subprocess.Popen(zenohd_argv(binary, deploy_overrides(f"tls/127.0.0.1:{port}", secrets)),
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                stack.callback(lambda: (router.kill(), router.wait(10)))
                runners["zenohd"] = _Distributed(stack, checkpoints, [task], f"tls/127.0.0.1:{port}", secrets,
                                                 router.pid)
                stack.callback(runners["zenohd"].close)
        names = list(runners)
        for name in names if warmup else ():  # warm-up: one episode each, not counted
            runners[name].episode(plan[0], counted=False)
        for i, ep in enumerate(plan):  # interleaved, the order rotating: drift in the load falls on all alike
            for name in names[i % len(names):] + names[: i % len(names)]:
                runners[name].episode(ep)
    for name, runner in runners.items():
        doc["modes"][name] = runner.result()
    base = doc["modes"].get("inproc")
    if base is not None:
        doc["transport"] = {m: transport(d, base) for m, d in doc["modes"].items() if m != "inproc" and "stages" in d}
    doc["machine"]["loadavg_end"] = list(os.getloadavg())
    for d in doc["modes"].values():
        d.pop("chunks", None)  # the raw chunks were for the pairing; the summary stays
    return doc


def command(
    checkpoints: Path = typer.Option(Path("checkpoints"), help="policy checkpoints (one folder per task)"),
    task: str = typer.Option("object-in-cup", help="task of the episodes"),
    nominal: str = typer.Option("pen", help="the nominal (ID) condition"),
    ood: str = typer.Option("pencil", help="the OOD condition (ABA intervenes)"),
    episodes: int = typer.Option(3, min=1, max=100, help="episodes per condition and mode (after one warm-up)"),
    seed: int = typer.Option(5200, min=0, help="seed of the first episode of each condition (validation split)"),
    mode: list[str] = typer.Option(["inproc", "hub", "zenohd"], "--mode", help="inproc, hub, zenohd (repeatable)"),
    out: Path | None = typer.Option(None, help="also write the JSON document here"),
    low_latency: bool = typer.Option(False, "--low-latency", help="hold the CPUs out of deep idle throughout "
                                     "(/dev/cpu_dma_latency at 0, as `aba up --low-latency`; needs root)"),
) -> None:
    """The whole loop in one process, on the embedded hub and through zenohd, per stage (prints JSON)."""
    bad = sorted(set(mode) - {"inproc", "hub", "zenohd"})
    if bad:
        raise typer.BadParameter(f"unknown mode(s) {bad}: use inproc, hub, zenohd", param_hint="--mode")
    from aba_runtime.latency import LatencyError

    try:
        doc = run(checkpoints, task, nominal, ood, episodes, seed, tuple(mode), low_latency=low_latency)
    except LatencyError as exc:
        raise typer.BadParameter(str(exc), param_hint="--low-latency") from None
    text = json.dumps(doc, indent=2)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text + "\n")
    typer.echo(text)


if __name__ == "__main__":  # the in-process twin's child: CHECKPOINTS TASK... (see _serve_inproc)
    _serve_inproc(Path(sys.argv[1]), sys.argv[2:])
