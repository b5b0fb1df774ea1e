"""``aba monitor``: a live view of a running system, built only from what it already announces.

* **Service graph** — a liveliness subscriber (with history) on ``aba/<ns>/alive/**``: each
  instance appears when its token does and is shown as gone (with the time) when it disappears;
  every ``interval`` s one status query on ``aba/<ns>/*/*/status`` (``ServiceStatus``: state,
  uptime, served counts and mean service time per key, refusals by reason). A matcher worker's
  load is its served matches per second between two polls, and its busy fraction that rate ×
  its mean service time.
* **Traffic** — one subscriber on ``aba/<ns>/**``: per key, messages/s and bytes/s over the last
  ``window`` s, and totals. (Queries and replies are not samples; they show in the services'
  served counts.)
* **Episode** — decoded from the streams the sim, controller, detector and expert publish
  (``proto/KEYS.md``): ``sim/obs`` (task, condition, step; the limit per task is
  :data:`STEP_LIMITS`), ``sim/action`` (the method, from ``ActionChunk.source``), ``detector/verdict``
  (OOD score against λ, as a sparkline), ``expert/log`` (questions and answers, paired by request
  id) and ``sim/episode`` (sub-goals, success). An intervention is a chunk an intervening method
  sends while the episode's latest verdict is OOD.

The monitor is read-only: it declares no publisher, puts nothing, and its only query is the status
query above (``tests/integration/test_tools.py`` checks its session's declarations).
``--once --json`` prints one snapshot (after ``window`` s of listening) for scripts and tests.
``--foxglove`` also serves the decoded channels live to Foxglove (:mod:`aba.tools.foxglove_live`),
fed from the same subscriber.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from aba_domain import methods
from aba_proto import (
    ActionChunk,
    EpisodeSummary,
    FeedbackReply,
    FeedbackRequest,
    Keys,
    Observation,
    OODVerdict,
    ProtocolError,
    ServiceStatus,
    decode,
)

#: control-step limit per task (``services.sim.tasks``' ``max_steps``; a unit test keeps them equal)
STEP_LIMITS = {"sweep-trash": 80, "object-in-cup": 120}
SPARK = "▁▂▃▄▅▆▇█"
_EPISODE_KEYS = {"sim/obs": Observation, "sim/action": ActionChunk, "detector/verdict": OODVerdict,
                 "expert/log": (FeedbackRequest, FeedbackReply), "sim/episode": EpisodeSummary}


def sparkline(values: list[float], threshold: float | None = None, width: int = 40) -> str:
    """The last ``width`` values as block characters, scaled to [min, max] of them and λ."""
    vals = values[-width:]
    if not vals:
        return ""
    lo, hi = min(vals), max(vals)
    if threshold is not None:
        lo, hi = min(lo, threshold), max(hi, threshold)
    span = (hi - lo) or 1.0
    return "".join(SPARK[min(len(SPARK) - 1, int((v - lo) / span * (len(SPARK) - 1) + 0.5))] for v in vals)


@dataclass
class Instance:
    """One service instance seen through its liveliness token."""

    service: str
    instance_id: str
    first_seen: float
    alive: bool = True
    gone_at: float | None = None
    status: ServiceStatus | None = None
    status_at: float = 0.0
    load_per_s: dict[str, float] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        st = self.status
        stats = st.stats if st else {}
        served = {k.partition(":")[2]: int(v) for k, v in stats.items() if k.startswith("served:")}
        mean_ms = {k.partition(":")[2]: round(v, 3) for k, v in stats.items() if k.startswith("served_mean_ms:")}
        busy = {k: round(rate * mean_ms.get(k, 0.0) / 1e3, 4) for k, rate in self.load_per_s.items()}
        started = (self.status_at - st.uptime_s) if st else self.first_seen
        return {"service": self.service, "instance": self.instance_id, "alive": self.alive,
                "since": round(started, 3), "gone_at": None if self.gone_at is None else round(self.gone_at, 3),
                "state": st.state if st else ("gone" if not self.alive else "unknown"),
                "pid": st.pid if st else None, "uptime_s": round(st.uptime_s, 3) if st else None,
                "served": served, "mean_ms": mean_ms, "load_per_s": {k: round(v, 3) for k, v in self.load_per_s.items()},
                "busy": busy, "rejected": dict(st.rejected) if st else {},
                "other": {k: v for k, v in stats.items() if ":" not in k}}


@dataclass
class KeyTraffic:
    """Arrivals on one key: (time, bytes) within the window, and totals."""

    times: deque[tuple[float, int]] = field(default_factory=deque)
    messages: int = 0
    bytes: int = 0
    last: float = 0.0


@dataclass
class Episode:
    """The episode in progress (or the last one), as the streams tell it."""

    episode_id: str
    task: str = ""
    condition: str = ""
    method: str = ""
    step: int = 0
    done: bool = False
    started: float = 0.0
    scores: list[float] = field(default_factory=list)
    threshold: float | None = None
    ood: bool = False
    ood_verdicts: int = 0
    chunks: int = 0
    interventions: int = 0
    expert: list[dict[str, Any]] = field(default_factory=list)
    subgoals: dict[str, bool] | None = None
    success: bool | None = None

    def to_json(self) -> dict[str, Any]:
        return {"episode_id": self.episode_id, "task": self.task, "condition": self.condition, "method": self.method,
                "step": self.step, "limit": STEP_LIMITS.get(self.task), "done": self.done,
                "ood_score": self.scores[-1] if self.scores else None, "threshold": self.threshold,
                "is_ood": self.ood, "ood_scores": [round(s, 5) for s in self.scores[-60:]],
                "ood_verdicts": self.ood_verdicts, "chunks": self.chunks, "interventions": self.interventions,
                "expert": self.expert[-10:], "subgoals": self.subgoals, "success": self.success}


class MonitorState:
    """Everything the monitor knows; fed by the Zenoh callbacks, read by :meth:`snapshot`. Thread-safe."""

    def __init__(self, keys: Keys, window: float = 5.0) -> None:
        self.keys, self.window = keys, window
        self.instances: dict[tuple[str, str], Instance] = {}
        self.traffic: dict[str, KeyTraffic] = {}
        self.episode: Episode | None = None
        self.previous: Episode | None = None
        self.undecodable: dict[str, int] = {}
        self._lock = threading.Lock()
        self._t0 = time.time()

    # ------------------------------------------------------------------ inputs
    def on_alive(self, service: str, instance_id: str, alive: bool, now: float | None = None) -> None:
        now = time.time() if now is None else now
        with self._lock:
            inst = self.instances.get((service, instance_id))
            if alive:
                if inst is None or not inst.alive:
                    self.instances[(service, instance_id)] = Instance(service, instance_id, now)
            elif inst is not None:
                inst.alive, inst.gone_at = False, now

    def on_status(self, st: ServiceStatus, now: float | None = None) -> None:
        now = time.time() if now is None else now
        with self._lock:
            inst = self.instances.get((st.service, st.instance_id))
            if inst is None:  # status before its token (or token missed): it is live, it answered
                inst = self.instances[(st.service, st.instance_id)] = Instance(st.service, st.instance_id, now)
            if inst.status is not None and now > inst.status_at:
                dt = now - inst.status_at
                inst.load_per_s = {k.partition(":")[2]: max(0.0, (v - inst.status.stats.get(k, 0.0)) / dt)
                                   for k, v in st.stats.items() if k.startswith("served:")}
            inst.status, inst.status_at = st, now

    def on_sample(self, key: str, payload: bytes, now: float | None = None) -> None:
        now = time.time() if now is None else now
        with self._lock:
            tr = self.traffic.setdefault(key, KeyTraffic())
            tr.times.append((now, len(payload)))
            tr.messages += 1
            tr.bytes += len(payload)
            tr.last = now
            while tr.times and tr.times[0][0] < now - self.window:
                tr.times.popleft()
        rel = key[len(self.keys.root) + 1:] if key.startswith(self.keys.root + "/") else ""
        cls = _EPISODE_KEYS.get(rel)
        if cls is None:
            return
        try:
            msg = decode(payload, cls)
        except ProtocolError:
            with self._lock:
                self.undecodable[key] = self.undecodable.get(key, 0) + 1
            return
        with self._lock:
            self._on_message(msg, now)

    def _episode_for(self, episode_id: str, now: float) -> Episode:
        if self.episode is None or self.episode.episode_id != episode_id:
            if self.previous is not None and self.previous.episode_id == episode_id:
                return self.previous  # a late message of the episode just finished
            if self.episode is not None:
                self.previous = self.episode
            self.episode = Episode(episode_id, started=now)
        return self.episode

    def _on_message(self, msg: Any, now: float) -> None:
        if isinstance(msg, FeedbackReply):  # no episode id: pair it with its question
            for ep in (self.episode, self.previous):
                for q in ep.expert if ep else []:
                    if q["request_id"] == msg.request_id:
                        q.update(answer=msg.text, expert=msg.expert, timed_out=msg.timed_out,
                                 latency_s=round(msg.latency_s, 3))
                        return
            return
        ep = self._episode_for(msg.episode_id, now)
        if isinstance(msg, Observation):
            ep.task, ep.condition = msg.task or ep.task, msg.condition or ep.condition
            ep.step, ep.done = max(ep.step, msg.step), ep.done or msg.done
        elif isinstance(msg, ActionChunk):
            ep.method = msg.source or ep.method
            ep.chunks += 1
            try:
                intervenes = methods.get(ep.method).intervenes
            except (KeyError, ValueError):
                intervenes = False
            ep.interventions += int(ep.ood and intervenes)
        elif isinstance(msg, OODVerdict):
            ep.scores.append(float(msg.score))
            del ep.scores[:-500]
            ep.threshold, ep.ood = float(msg.threshold), bool(msg.is_ood)
            ep.ood_verdicts += int(msg.is_ood)
        elif isinstance(msg, FeedbackRequest):
            ep.task = ep.task or msg.task
            ep.expert.append({"request_id": msg.request_id, "step": msg.step, "reason": msg.reason,
                              "labels": list(msg.labels), "in_force": msg.description, "error": msg.error,
                              "answer": None})
            del ep.expert[:-50]
        elif isinstance(msg, EpisodeSummary):
            ep.task, ep.condition = msg.task, msg.condition
            ep.step, ep.done = max(ep.step, msg.steps), True
            ep.subgoals, ep.success = dict(msg.subgoals), bool(msg.success)

    # ------------------------------------------------------------------ output
    def snapshot(self, now: float | None = None) -> dict[str, Any]:
        """One JSON-ready picture: services, per-key traffic, the episode (and the one before)."""
        now = time.time() if now is None else now
        with self._lock:
            services = [i.to_json() for i in sorted(self.instances.values(), key=lambda i: (i.service, i.instance_id))]
            span = min(self.window, max(1e-3, now - self._t0))
            keys = []
            for key, tr in sorted(self.traffic.items()):
                recent = [(t, b) for t, b in tr.times if t >= now - self.window]
                keys.append({"key": key, "messages": tr.messages, "bytes": tr.bytes,
                             "rate_hz": round(len(recent) / span, 3),
                             "bytes_per_s": round(sum(b for _, b in recent) / span, 1),
                             "last_s_ago": round(now - tr.last, 3)})
            return {"namespace": self.keys.namespace, "time": round(now, 3), "window_s": self.window,
                    "services": services, "live": sum(1 for s in services if s["alive"]), "keys": keys,
                    "episode": self.episode.to_json() if self.episode else None,
                    "previous_episode": self.previous.to_json() if self.previous else None,
                    "undecodable": dict(self.undecodable)}


class Monitor:
    """The monitor's Zenoh side: a liveliness subscriber, a subscriber, and the status query."""

    def __init__(self, session: Any, keys: Keys, window: float = 5.0, status_timeout: float = 2.0,
                 on_sample: Callable[[str, bytes], None] | None = None) -> None:
        """``on_sample``: also hand every sample's (key, payload) to it (``--foxglove``: the live
        server), from the same subscriber; it must not block."""
        import zenoh

        self.session, self.keys, self.status_timeout = session, keys, status_timeout
        self._also = on_sample
        self.state = MonitorState(keys, window)
        self._zenoh = zenoh
        self._alive = session.liveliness().declare_subscriber(keys.alive_all, self._on_alive, history=True)
        self._sub = session.declare_subscriber(f"{keys.root}/**", self._on_sample)

    def _on_alive(self, sample: Any) -> None:
        parsed = self.keys.parse_alive(str(sample.key_expr))
        if parsed is not None:
            self.state.on_alive(*parsed, alive=sample.kind == self._zenoh.SampleKind.PUT)

    def _on_sample(self, sample: Any) -> None:
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        self.state.on_sample(key, payload)
        if self._also is not None:
            self._also(key, payload)

    def poll_status(self) -> int:
        """Ask every instance for its status (one query); the number of replies."""
        z = self._zenoh
        n = 0
        replies = self.session.get(self.keys.status_all, target=z.QueryTarget.ALL,
                                   consolidation=z.ConsolidationMode.NONE, timeout=self.status_timeout)
        for r in replies:
            if r.ok is None:
                continue
            try:
                self.state.on_status(decode(r.ok.payload.to_bytes(), ServiceStatus))
                n += 1
            except ProtocolError:
                continue
        return n

    def close(self) -> None:
        for d in (self._sub, self._alive):
            with contextlib.suppress(Exception):  # the session is already closed
                d.undeclare()


# ---------------------------------------------------------------------- the dashboard


def _ago(t: float | None, now: float) -> str:
    if t is None:
        return ""
    s = max(0.0, now - t)
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.0f} min" if s < 7200 else f"{s / 3600:.1f} h"


def _si(x: float) -> str:
    for unit, f in (("M", 1e6), ("k", 1e3)):
        if abs(x) >= f:
            return f"{x / f:.1f} {unit}"
    return f"{x:.0f} "


def render(snap: dict[str, Any], endpoint: str = "") -> Any:
    """The dashboard (a rich renderable) of a :meth:`MonitorState.snapshot`."""
    from rich.console import Group
    from rich.panel import Panel
    from rich.table import Table
    from rich.text import Text

    now = snap["time"]
    services = Table(title=f"services on {endpoint or 'the hub'} — namespace {snap['namespace']} "
                           f"({snap['live']} live)", expand=True, title_justify="left")
    for col in ("service", "instance", "state", "since", "served", "mean ms", "load /s", "rejected"):
        services.add_column(col, overflow="fold")
    for s in snap["services"]:
        work = [k for k in s["served"] if k != "status"]  # the status queries are the monitor's own
        served = ", ".join(f"{k} {s['served'][k]}" for k in work)
        mean = ", ".join(f"{k} {s['mean_ms'][k]:.1f}" for k in work if k in s["mean_ms"])
        load = ", ".join(f"{k} {s['load_per_s'][k]:.1f} ({100 * s['busy'].get(k, 0):.0f} %)" for k in work
                         if s["load_per_s"].get(k))
        rejected = ", ".join(f"{r[:40]} ×{n}" for r, n in s["rejected"].items())
        style = "" if s["alive"] else "dim strike"
        state = s["state"] if s["alive"] else f"gone {_ago(s['gone_at'], now)} ago"
        services.add_row(s["service"], s["instance"], state, _ago(s["since"], now), served, mean, load, rejected,
                         style=style)
    traffic = Table(title=f"traffic (last {snap['window_s']:.0f} s)", expand=True, title_justify="left")
    for col in ("key", "msg/s", "bytes/s", "messages", "bytes", "last"):
        traffic.add_column(col, justify="right" if col != "key" else "left")
    for k in snap["keys"]:
        traffic.add_row(k["key"], f"{k['rate_hz']:.1f}", f"{_si(k['bytes_per_s'])}B", str(k["messages"]),
                        f"{_si(k['bytes'])}B", f"{k['last_s_ago']:.1f} s ago")
    parts: list[Any] = [services, traffic]
    ep = snap["episode"]
    if ep:
        lines = Text()
        limit = f" / {ep['limit']}" if ep["limit"] else ""
        lines.append(f"{ep['episode_id']}  {ep['task']} / {ep['condition']}  method {ep['method'] or '?'}  "
                     f"step {ep['step']}{limit}{'  (done)' if ep['done'] else ''}\n", style="bold")
        if ep["ood_score"] is not None:
            flag = ("OOD", "red") if ep["is_ood"] else ("ID", "green")
            lines.append(f"OOD score {ep['ood_score']:.4f} vs λ {ep['threshold']:.4f} ")
            lines.append(flag[0], style=flag[1])
            lines.append(f"  {sparkline(ep['ood_scores'], ep['threshold'])}\n")
        lines.append(f"chunks {ep['chunks']}, OOD verdicts {ep['ood_verdicts']}, interventions {ep['interventions']}\n")
        if ep["subgoals"] is not None:
            goals = " ".join(f"{k}{'✓' if v else '✗'}" for k, v in ep["subgoals"].items())
            lines.append(f"sub-goals {goals}  {'success' if ep['success'] else 'failure'}\n")
        for q in ep["expert"][-5:]:
            lines.append(f"expert @ step {q['step']} ({q['reason']}): ", style="cyan")
            ans = q["answer"]
            lines.append(("…waiting" if ans is None else ans) + (" (timed out)" if q.get("timed_out") else "") + "\n")
        parts.append(Panel(lines, title="episode", title_align="left"))
    else:
        parts.append(Panel(Text("no episode seen yet"), title="episode", title_align="left"))
    return Group(*parts)
