"""The service processes a fuzz is aimed at, before and after: :class:`InstanceStats` per instance
— its VmRSS (``/proc/<pid>/status``, MiB), split into RssAnon (its own memory) and RssShmem
(shared memory it maps: Zenoh's segments of the peers that sent it payloads over 3 KB, the
fuzzer's among them), peak (VmHWM), whether the process is still the same live one (its start
time, so a reused pid does not count), and its status reply's rejected-message count (the only
trace a put leaves). Linux ``/proc`` reading and status queries only; no payloads.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import zenoh

from aba_lab.chaos.fuzz_keys import FuzzTarget
from aba_proto import ProtocolError, ServiceStatus
from aba_runtime.clients import query
from aba_runtime.retry import ServiceError


def _proc_status(pid: int) -> dict[str, str]:
    try:
        with open(f"/proc/{pid}/status") as f:
            return dict(line.rstrip("\n").split(":\t", 1) for line in f if ":\t" in line)
    except OSError:
        return {}


def _mib(status: Mapping[str, str], key: str) -> float | None:
    value = status.get(key, "").split()
    return round(int(value[0]) / 1024, 1) if value else None


def _start_time(pid: int) -> str:
    """The process's start time (clock ticks since boot): a reused pid has another one."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return ""


def _alive(pid: int, started: str) -> bool:
    state = _proc_status(pid).get("State", "Z")
    return not state.startswith(("Z", "X")) and bool(started) and _start_time(pid) == started


def service_statuses(session: zenoh.Session, targets: Sequence[FuzzTarget], timeout_s: float) -> dict[str, ServiceStatus]:
    out = {}
    for t in targets:
        if t.instance:
            try:
                out[t.instance] = query(session, t.key, None, ServiceStatus, timeout=timeout_s)  # type: ignore[assignment]
            except (ServiceError, ProtocolError):
                continue
    return out


@dataclass
class InstanceStats:
    """One service instance before and after the fuzz."""

    pid: int
    started: str
    rss_before_mb: float | None
    anon_before_mb: float | None = None  # RssAnon: the process's own heap and stacks
    shmem_before_mb: float | None = None  # RssShmem: mapped shared memory (Zenoh's, from its peers)
    rss_after_mb: float | None = None
    anon_after_mb: float | None = None
    shmem_after_mb: float | None = None
    peak_mb: float | None = None
    alive: bool = False
    rejected_before: int | None = None
    rejected_after: int | None = None
    pid_after: int | None = None  # the pid its status reply gave after (another one: it was restarted)
    liveliness_drops: int = 0  # times its own liveliness token went away during the fuzz (its link to the hub dropped)

    def to_json(self) -> dict[str, Any]:
        def growth(before: float | None, after: float | None) -> float | None:
            return None if before is None or after is None else round(after - before, 1)

        return {**dataclasses.asdict(self), "growth_mb": growth(self.rss_before_mb, self.rss_after_mb),
                "anon_growth_mb": growth(self.anon_before_mb, self.anon_after_mb),
                "shmem_growth_mb": growth(self.shmem_before_mb, self.shmem_after_mb)}


def measure_before(pids: Mapping[str, int], statuses: Mapping[str, ServiceStatus]) -> dict[str, InstanceStats]:
    """Each instance's figures before the fuzz: the status replies' pids, overridden by ``pids``."""
    all_pids = {**{iid: s.pid for iid, s in statuses.items()}, **pids}
    out = {}
    for iid, pid in all_pids.items():
        st, proc = statuses.get(iid), _proc_status(pid)
        out[iid] = InstanceStats(pid, _start_time(pid), _mib(proc, "VmRSS"), _mib(proc, "RssAnon"),
                                 _mib(proc, "RssShmem"), rejected_before=sum(st.rejected.values()) if st else None)
    return out


def measure_after(instances: Mapping[str, InstanceStats], statuses: Mapping[str, ServiceStatus],
                  drops: Mapping[str, int]) -> None:
    """Fill in each instance's figures after the fuzz (``drops``: its own token losses)."""
    for iid, i in instances.items():
        i.liveliness_drops = drops.get(iid, 0)
        proc = _proc_status(i.pid)
        i.rss_after_mb, i.peak_mb = _mib(proc, "VmRSS"), _mib(proc, "VmHWM")
        i.anon_after_mb, i.shmem_after_mb = _mib(proc, "RssAnon"), _mib(proc, "RssShmem")
        i.alive = _alive(i.pid, i.started)
        st = statuses.get(iid)
        if st is not None:
            i.rejected_after, i.pid_after = sum(st.rejected.values()), st.pid


def rss_mb(pid: int) -> float | None:
    """VmRSS of ``pid`` in MiB (None: no such process)."""
    return _mib(_proc_status(pid), "VmRSS")
