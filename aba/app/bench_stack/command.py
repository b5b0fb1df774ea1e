"""``aba bench stack``: the same closed loop three ways, side by side in one run.

(a) **inproc**: every service's code in one process, no Zenoh (:mod:`.inproc`), run in a child
    process of its own so that its CPU time and peak memory are its own;
(b) **hub**: the services as processes on the embedded hub (``aba up``'s default);
(b′) **handoff**: the hand-off loop (:mod:`aba.app.handoff`: each chunk's calls handed from
    service to service instead of queried one by one) on the same services as (b);
(c) **zenohd**: the same services through ``zenohd`` 1.10.2 with ``deploy/zenohd.json5`` (TLS,
    authentication, access control), where the binary is built (skipped, saying so, where not).

Each runs the same episodes (ABA on one nominal ID and one OOD condition, the same validation
seeds), timed per stage in the controller (:mod:`.timing`). Reported per mode: per-chunk and
per-step latency p50/p99 by stage, the control rate of nominal and OOD chunks, CPU seconds per
control step of every process, peak RSS of every process; and the transport: (b) − (a) and
(c) − (a) per control step (p50/p99 of each side, and paired chunk by chunk when the episodes
took the same steps). The sim and the policy are deterministic for a seed, so the modes execute
the same chunks; ``paired`` says whether they did. That difference also holds the services'
compute running at another speed in processes of their own, and two runs' noise; so the
transport is also measured in the distributed loop itself (``measured``: each call's round trip
minus the service's server timing, :mod:`aba_proto.timing`), and its floor (:mod:`.floor`: an
empty query to an echo process on the hub, and an empty put handed on through relay processes,
the floor of a loop whose services hand their results on). ``--low-latency`` holds the CPUs out of deep idle
for the whole run (:mod:`aba.runtime.latency`).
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

from ..bench_aba.machine import process_cpu_s as cpu_s
from ..bench_footprint import memory_of
from .timing import STAGES, Chunk, ChunkLog
from .timing import pct as _pct


def _episode(session: Any, keys: Any, ep: dict, log: ChunkLog, pool: Any, clients: Any, handoff: bool = False) -> dict:
    """One episode of the plan, timed into ``log``; its outcome. ``handoff``: by the hand-off loop."""
    from ..episode import AbaConfig
    from ..rollout import run_episode

    rec = run_episode(session, keys, ep["task"], ep["condition"], ep["seed"], ep["method"], timeout=60,
                      pool=log.wrap(pool), clients=log.factory(clients), config=AbaConfig(handoff=handoff))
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
        self.proc = subprocess.Popen([sys.executable, "-m", "aba.app.bench_stack.command", str(checkpoints), *tasks],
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
    from aba_proto import Keys

    from .inproc import InProcessSystem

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
        from aba.runtime.clients import MatcherPool
        from aba.runtime.launcher import Launcher, default_specs
        from aba.runtime.retry import Retrier
        from aba.runtime.transport import client_config, free_port, load_credentials, open_session

        from ..rollout import zenoh_clients

        super().__init__()
        ca = str(secrets / "ca.pem") if secrets else None
        extra = {"policy": ["--checkpoints", str(checkpoints)], "detector": ["--checkpoints", str(checkpoints)],
                 "matcher": ["--checkpoints", str(checkpoints), *[a for t in tasks for a in ("--preload", t)]]}
        launcher = stack.enter_context(Launcher(namespace=f"bench{uuid.uuid4().hex[:8]}", port=free_port(),
                                                specs=default_specs(1, extra), router=router, credentials=secrets,
                                                tls_ca=ca))
        launcher.wait_ready(240)
        if router is None:  # as ``aba rollout`` does (aba.app.experiment.System): the hub's own session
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
        self.run(self, ep, counted, self.clients)

    def run(self, mode: _Mode, ep: dict, counted: bool, clients: Any, handoff: bool = False) -> None:
        """One episode on these services, counted in ``mode`` (this one, or the hand-off loop's)."""
        c0 = {name: cpu_s(pid) for name, pid in self.pids.items()}
        log = mode.log if counted else ChunkLog()
        done = _episode(self.session, self.keys, ep, log, self.pool, clients, handoff)
        if counted:  # the controller's CPU here includes the other modes' clients only while they run: none
            mode.episodes.append(done)
            for name, pid in self.pids.items():
                mode.cpu[name] = mode.cpu.get(name, 0.0) + cpu_s(pid) - c0[name]

    def peaks(self) -> dict[str, float]:
        """Peak RSS (MiB) of every service process (not this one)."""
        return {name: memory_of(pid)["peak_rss_mb"] for name, pid in self.pids.items() if name != "controller (this process)"}

    def close(self) -> None:
        self.peak = self.peaks()


class _Handoff(_Mode):
    """Mode (b′) **handoff**: the hand-off loop (:mod:`aba.app.handoff`) on the hub's services (the
    same processes as mode (b), its episodes interleaved with theirs); peak RSS is theirs."""

    def __init__(self, hub: _Distributed) -> None:
        from aba.runtime.retry import Retrier

        from ..rollout import zenoh_clients

        super().__init__()
        self.hub = hub
        self.clients = zenoh_clients(hub.session, hub.keys, 60.0, Retrier(), handoff=True)

    def episode(self, ep: dict, counted: bool = True) -> None:
        self.hub.run(self, ep, counted, self.clients, handoff=True)

    def close(self) -> None:
        self.peak = self.hub.peaks()


def _per_step(per_step: list[float], steps: list[int]) -> dict[str, float]:
    """p50/p99 over control steps: each step carries its chunk's value (a 1-step chunk weighs one
    step, an 8-step chunk eight)."""
    every = np.repeat(np.asarray(per_step, dtype=np.float64), np.maximum(np.asarray(steps), 1))
    return {"p50": _pct(every, 50), "p99": _pct(every, 99)}


def measured_transport(dist: dict[str, Any]) -> dict[str, Any]:
    """The transport measured in the distributed loop itself (ms): each call's round trip minus the
    service's own time (its server timing), summed per chunk and divided by the chunk's control
    steps; p50/p99 over control steps and over chunks, per stage, over nominal and OOD chunks and
    over the chunks that asked the expert nothing (``no_expert``: a question adds its own round
    trips, and the first match's, to its chunk), the share of control steps in the chunks with a
    question and their calls and steps (medians), and how many chunks carried no timings (left out)."""
    chunks = [Chunk(**c) for c in dist["chunks"]]
    timed = [c for c in chunks if c.transport_ms is not None]
    out: dict[str, Any] = {"chunks": len(timed), "untimed_chunks": len(chunks) - len(timed)}
    if not timed:
        return out
    per_step = [c.transport_ms / max(c.steps, 1) for c in timed]  # type: ignore[operator]
    out["per_step_ms"] = _per_step(per_step, [c.steps for c in timed])
    out["per_step_ms_over_chunks"] = {"p50": _pct(per_step, 50), "p99": _pct(per_step, 99)}
    out["per_chunk_ms"] = {"p50": _pct([c.transport_ms for c in timed], 50),
                           "p99": _pct([c.transport_ms for c in timed], 99)}
    ood = [c for c in timed if c.ood]
    quiet = [c for c in timed if "expert" not in c.ms]  # the chunks that asked the expert nothing
    for kind, sub in (("nominal", [c for c in timed if not c.ood]), ("ood", ood), ("no_expert", quiet)):
        if sub:
            out[kind] = _per_step([c.transport_ms / max(c.steps, 1) for c in sub], [c.steps for c in sub])  # type: ignore[operator]
    asked = [c for c in timed if "expert" in c.ms]
    out["expert_chunks"] = len(asked)
    if asked:  # the share of control steps in chunks with a question, and what such a chunk makes
        out["expert_steps_share"] = round(sum(max(c.steps, 1) for c in asked) / sum(max(c.steps, 1) for c in timed), 4)
        out["expert_chunk_calls_p50"] = float(np.median([c.calls for c in asked]))
        out["expert_chunk_steps_p50"] = float(np.median([c.steps for c in asked]))
    if ood:  # how many dependent exchanges an OOD chunk makes, over how many control steps
        out["ood_chunk_calls_p50"] = float(np.median([c.calls for c in ood]))
        out["ood_chunk_steps_p50"] = float(np.median([c.steps for c in ood]))
    out["per_call_ms"] = {st: {"p50": _pct(v, 50), "p99": _pct(v, 99), "calls": len(v)}
                          for st in STAGES if (v := [c.ms[st] - c.service_ms[st] for c in timed if st in c.ms])}
    segments = segments_summary(timed)
    if segments:
        out["chain_segments_us"] = segments
    return out


def segments_summary(chunks: list[Chunk]) -> dict[str, Any]:
    """Where the hand-off chains' transport went: p50/p99 (µs) of each segment over the chains that
    had it (``aba_proto.timing.chain_segments``: the legs, the waits for a hop's thread, the
    controller's encoding and wake-up), in route order; and ``explained``: the segments' sum over
    the ``handoff`` stage's (a chain's time beyond its hops' own work), all chains together. {}
    without chains (the query loop)."""
    chains = [seg for c in chunks for seg in c.segments_us]
    if not chains:
        return {}
    names = list(max(chains, key=len))
    names += [k for seg in chains for k in seg if k not in names]
    out: dict[str, Any] = {k: {"p50": round(_pct(v, 50), 1), "p99": round(_pct(v, 99), 1), "n": len(v)}
                           for k in names if (v := [seg[k] for seg in chains if k in seg])}
    handoff_ms = sum(c.ms.get("handoff", 0.0) - c.service_ms.get("handoff", 0.0) for c in chunks if c.segments_us)
    if handoff_ms > 0:
        out["explained"] = round(sum(sum(seg.values()) for seg in chains) / 1e3 / handoff_ms, 3)
    return out


def as_chains(chunks: list[dict], episode_steps: list[int]) -> list[dict]:
    """Query-loop chunks booked as the hand-off loop books its own: its chain plans and executes a
    chunk, then encodes and scores the next chunk's observation, so every chunk's encode and detect
    go to the chunk before it in its episode (the first keeps its own, which that loop makes
    before its first chunk's chain). ``episode_steps``: each episode's control steps, in order (its chunks' steps sum to
    it); where they do not add up, the chunks are returned as they are."""
    out: list[dict] = []
    i = 0
    for steps in episode_steps:
        episode, total = [], 0
        while total < steps and i < len(chunks):
            episode.append(chunks[i])
            total += chunks[i]["steps"]
            i += 1
        if total != steps:
            return chunks
        for k, c in enumerate(episode):
            ms = {s: v for s, v in c["ms"].items() if k == 0 or s not in ("encode", "detect")}
            for s in ("encode", "detect") if k + 1 < len(episode) else ():
                if s in episode[k + 1]["ms"]:
                    ms[s] = ms.get(s, 0.0) + episode[k + 1]["ms"][s]
            out.append({**c, "ms": ms})
    return out if i == len(chunks) else chunks


def transport(dist: dict[str, Any], inproc: dict[str, Any], chained: bool = False) -> dict[str, Any]:
    """What the distribution adds per control step (ms): p50/p99 of each side's per-step time,
    differenced, per chunk kind; and chunk by chunk where both executed the same chunks — split
    into the transport measured in the loop (:func:`measured_transport`) and the services' own
    time there against the same code's time in one process (``service_vs_inproc``). ``chained``:
    ``dist`` is the hand-off loop, its chunks paired with the in-process ones booked its way
    (:func:`as_chains`)."""
    out: dict[str, Any] = {"measured": measured_transport(dist)}
    for kind in ("nominal", "ood"):
        a, b = inproc["stages"].get(kind), dist["stages"].get(kind)
        if a and b:
            out[kind] = {q: round(b["per_step_ms"][q] - a["per_step_ms"][q], 3) for q in ("p50", "p99")}
    ca, cb = inproc["chunks"], dist["chunks"]
    if chained:
        ca = as_chains(ca, [e["steps"] for e in inproc["episodes"]])
    paired = len(ca) == len(cb) and all(x["steps"] == y["steps"] and x["ood"] == y["ood"] for x, y in zip(ca, cb,
                                                                                                           strict=True))
    out["paired"] = paired
    if paired:
        whole = [sum(y["ms"].values()) - sum(x["ms"].values()) for x, y in zip(ca, cb, strict=True)]
        diff = [w / max(x["steps"], 1) for w, x in zip(whole, ca, strict=True)]
        out["paired_per_step_ms"] = {"p50": _pct(diff, 50), "p99": _pct(diff, 99)}
        out["paired_per_control_step_ms"] = _per_step(diff, [x["steps"] for x in ca])
        # the services' own time in the distributed loop minus the same work in one process, per chunk
        own = [sum(y.service_ms.values()) - sum(x["ms"].values())
               for x, y in zip(ca, (Chunk(**c) for c in cb), strict=True) if y.transport_ms is not None]
        if own:
            out["service_vs_inproc_per_chunk_ms"] = {"p50": _pct(own, 50), "p99": _pct(own, 99)}
        out["paired_per_chunk_ms"] = {"p50": _pct(whole, 50), "p99": _pct(whole, 99)}  # not divided by its steps
        # where the tail comes from: the chunks that differ most per step, stage by stage
        worst = sorted(range(len(diff)), key=lambda i: diff[i], reverse=True)[:5]
        out["worst_chunks"] = [{"chunk": i, "steps": ca[i]["steps"], "ood": ca[i]["ood"], "per_step_ms": round(diff[i], 3),
                                "stage_diff_ms": {k: round(cb[i]["ms"].get(k, 0.0) - ca[i]["ms"].get(k, 0.0), 3)
                                                  for k in sorted(set(ca[i]["ms"]) | set(cb[i]["ms"]))}}
                               for i in worst]
    return out


def run(checkpoints: Path, task: str, nominal: str, ood: str, episodes: int, seed: int,
        modes: tuple[str, ...], warmup: bool = True, low_latency: bool = False,
        floor_queries: int = 200) -> dict[str, Any]:
    """Run the benchmark (see the module docstring); the JSON document. ``warmup``: one episode
    on each mode first, not counted (off only for a smoke test). ``low_latency``: hold the CPUs
    out of deep idle throughout (:mod:`aba.runtime.latency`; every mode alike). With the hub, the
    transport's floor is measured after the episodes (:mod:`.floor`, ``floor_queries`` per pause)."""
    from aba.domain.seeds import split_of
    from aba.runtime.latency import CpuLatencyHold
    from aba.runtime.transport import free_port
    from aba.runtime.zenohd import ZENOHD_VERSION, deploy_overrides, find_zenohd, zenohd_argv

    from ..credentials import write_credentials, write_tls
    from ..experiment import command_line

    plan = [{"task": task, "condition": cond, "method": "aba", "seed": seed + i}
            for i in range(episodes) for cond in (nominal, ood)]
    doc: dict[str, Any] = {"what": "the closed loop in one process (inproc), as services on the embedded hub (hub), "
                                   "the hand-off loop on the same services (handoff) and through zenohd "
                                   f"{ZENOHD_VERSION} with TLS and access control (zenohd), all up at once and "
                                   "their episodes interleaved; see aba/app/bench_stack/command.py",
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
        hub_system = _Distributed(stack, checkpoints, [task]) if {"hub", "handoff"} & set(modes) else None
        if hub_system is not None and "hub" in modes:
            runners["hub"] = hub_system
            stack.callback(hub_system.close)
        if hub_system is not None and "handoff" in modes:
            runners["handoff"] = _Handoff(hub_system)
            stack.callback(runners["handoff"].close)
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
        hub = hub_system
        if hub is not None and floor_queries > 0:
            from .floor import CHAIN_LEGS, HOP_WORK_MS, Echo, chain_trips, relays, round_trips

            key = f"{hub.keys.root}/bench/echo"
            with Echo(hub.endpoint, key):
                doc["floor_ms"] = round_trips(hub.session, key, n=floor_queries)
            with relays(hub.endpoint, f"{hub.keys.root}/bench/chain", CHAIN_LEGS) as (first, last):
                doc["floor_chain_ms"] = {"legs": CHAIN_LEGS,
                                         **chain_trips(hub.session, first, last, n=floor_queries)}
            work = list(HOP_WORK_MS.values())
            with relays(hub.endpoint, f"{hub.keys.root}/bench/working", CHAIN_LEGS, work) as (first, last):
                doc["floor_working_ms"] = {  # after the loop's pause, each relay working first
                    "legs": CHAIN_LEGS, "work_ms": dict(HOP_WORK_MS),
                    **chain_trips(hub.session, first, last, n=floor_queries, gaps=(0.04,), working=len(work))}
    for name, runner in runners.items():
        doc["modes"][name] = runner.result()
    base = doc["modes"].get("inproc")
    if base is not None:
        doc["transport_ms_per_step"] = {m: transport(d, base, chained=m == "handoff") for m, d in doc["modes"].items()
                                        if m != "inproc" and "stages" in d}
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
    mode: list[str] = typer.Option(["inproc", "hub", "handoff", "zenohd"], "--mode",
                                   help="inproc, hub, handoff, zenohd (repeatable)"),
    out: Path | None = typer.Option(None, help="also write the JSON document here"),
    low_latency: bool = typer.Option(False, "--low-latency", help="hold the CPUs out of deep idle throughout "
                                     "(/dev/cpu_dma_latency at 0, as `aba up --low-latency`; needs root)"),
) -> None:
    """The whole loop in one process, on the embedded hub and through zenohd, per stage (prints JSON)."""
    bad = sorted(set(mode) - {"inproc", "hub", "handoff", "zenohd"})
    if bad:
        raise typer.BadParameter(f"unknown mode(s) {bad}: use inproc, hub, handoff, zenohd", param_hint="--mode")
    from aba.runtime.latency import LatencyError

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
