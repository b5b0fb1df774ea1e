"""``aba bench deploy``: what the deployment's router costs a control step, side by side in one run.

Two routers on loopback at once: (a) the embedded hub (a Python Zenoh session in router mode,
plain TCP, no access control — ``aba up``'s default) and (b) ``zenohd`` 1.10.2 with
``deploy/zenohd.json5``: TLS-only links, user/password authentication and access control, with
secrets made for the run (``aba.credentials``). On each, a responder declares a queryable as
the policy does (``brain`` credentials on zenohd) and a requester queries it, the two in separate
processes' worth of sessions (one each, in this process).

Per round, on each router in turn (so slow drift of the machine's load falls on both alike): one
query of a small payload (an ``OODVerdict``-sized 200 B) and one of an observation-sized payload
(two 96 × 96 × 3 images + proprioception, ≈ 55 KB, as a control step's ``sim/obs`` carries); the
round trip is timed in the requester (query sent → reply in). Reported: p50 / p99 per payload and
router, and the overhead of (b) over (a). Shared memory is off on both (it would bypass the links
whose cost is measured). A control step crosses the router about twice (the observation out, the
action chunk or a query reply back), so the per-step overhead is about twice the round trip's at
the observation size; the JSON says what was measured, not that estimate.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import typer

from aba_runtime.transport import (
    Credentials,
    TransportConfig,
    free_port,
    hub_config,
    open_session,
    tcp_endpoint,
)
from aba_runtime.zenohd import ZENOHD_VERSION, deploy_overrides, find_zenohd, zenohd_argv

SIZES = {"small": 200, "observation": 2 * 96 * 96 * 3 + 40}
KEY = "aba/benchdeploy/policy/echo"


def _pct(values: list[float], q: float) -> float:
    return round(float(np.percentile(values, q)), 3)


class _Pair:
    """A responder and a requester session on one router."""

    def __init__(self, endpoint: str, credentials: Credentials | None, tls_ca: str | None) -> None:
        def conf() -> TransportConfig:
            return TransportConfig(mode="client", connect=(endpoint,), credentials=credentials, tls_ca=tls_ca,
                                   shared_memory=False)

        self.server, self.client = open_session(conf()), open_session(conf())

        def answer(query: Any) -> None:
            with query:
                query.reply(query.key_expr, query.payload.to_bytes() if query.payload is not None else b"")

        self._q = self.server.declare_queryable(KEY, answer)
        # the queryable reaches the client through the router a moment after it is declared: a
        # query sent before then has no answerer (seen in CI), so wait for the first echo (bounded)
        deadline = time.monotonic() + 20.0
        while not self._echoes(b"ready"):
            if time.monotonic() > deadline:
                raise RuntimeError(f"no echo through {endpoint} within 20 s of declaring the queryable")
            time.sleep(0.1)

    def _echoes(self, payload: bytes, timeout: float = 2.0) -> bool:
        replies = list(self.client.get(KEY, payload=payload, timeout=timeout))
        return bool(replies) and replies[0].ok is not None and replies[0].ok.payload.to_bytes() == payload

    def round_trip_ms(self, payload: bytes) -> float:
        t0 = time.perf_counter()
        replies = list(self.client.get(KEY, payload=payload, timeout=10.0))
        dt = (time.perf_counter() - t0) * 1e3
        if not replies or replies[0].ok is None or len(replies[0].ok.payload.to_bytes()) != len(payload):
            raise RuntimeError("no echo")
        return dt

    def close(self) -> None:
        self._q.undeclare()
        self.client.close()
        self.server.close()


def run(rounds: int, warmup: int = 50) -> dict[str, Any]:
    """The benchmark (module docstring); the JSON document."""
    binary = find_zenohd()
    if binary is None:
        raise RuntimeError(f"zenohd {ZENOHD_VERSION} is not built here (`.ci/run` builds it with "
                           "`cargo install zenohd --version 1.10.2 --locked`; or set $ABA_ZENOHD)")
    from aba.credentials import write_credentials, write_tls

    rng = np.random.default_rng(0)
    payloads = {k: rng.integers(0, 255, n, dtype=np.uint8).tobytes() for k, n in SIZES.items()}
    with tempfile.TemporaryDirectory(prefix="aba-bench-deploy-") as tmp:
        secrets = Path(tmp)
        write_credentials(secrets)
        write_tls(secrets, ["127.0.0.1"], days=1)
        zport = free_port()
        zenohd = subprocess.Popen(zenohd_argv(binary, deploy_overrides(f"tls/127.0.0.1:{zport}", secrets)),
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        hub_port = free_port()
        hub = open_session(hub_config(hub_port))
        pairs: dict[str, _Pair] = {}
        try:
            deadline = time.monotonic() + 30
            while True:
                try:
                    brain = (secrets / "brain").read_text().strip().split(":", 1)
                    pairs["zenohd"] = _Pair(f"tls/127.0.0.1:{zport}", Credentials(*brain), str(secrets / "ca.pem"))
                    break
                except Exception:
                    if time.monotonic() > deadline or zenohd.poll() is not None:
                        raise
                    time.sleep(0.3)
            pairs["hub"] = _Pair(tcp_endpoint("127.0.0.1", hub_port), None, None)
            times: dict[str, dict[str, list[float]]] = {r: {k: [] for k in SIZES} for r in pairs}
            for i in range(warmup + rounds):
                for router in (("hub", "zenohd") if i % 2 == 0 else ("zenohd", "hub")):
                    for size, payload in payloads.items():
                        dt = pairs[router].round_trip_ms(payload)
                        if i >= warmup:
                            times[router][size].append(dt)
        finally:
            for p in pairs.values():
                p.close()
            hub.close()
            zenohd.kill()
            zenohd.wait(10)
    out: dict[str, Any] = {
        "what": "query round trip (ms) through the embedded hub (tcp, no access control) and zenohd "
                f"{ZENOHD_VERSION} with deploy/zenohd.json5 (TLS, usrpwd, access control), interleaved in one run",
        "rounds": rounds, "sizes_bytes": SIZES, "shared_memory": False,
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                    "loadavg": [round(x, 2) for x in os.getloadavg()]},
        "round_trip_ms": {r: {k: {"p50": _pct(v, 50), "p99": _pct(v, 99), "mean": round(statistics.fmean(v), 3)}
                              for k, v in t.items()} for r, t in times.items()},
    }
    out["overhead_ms"] = {k: {q: round(out["round_trip_ms"]["zenohd"][k][q] - out["round_trip_ms"]["hub"][k][q], 3)
                              for q in ("p50", "p99")} for k in SIZES}
    return out


def command(
    rounds: int = typer.Option(2000, min=10, max=1_000_000, help="timed round trips per payload and router"),
    out: Path | None = typer.Option(None, help="also write the JSON document here"),
) -> None:
    """Round-trip cost of the deployed router (zenohd, TLS, access control) against the embedded hub (prints JSON)."""
    try:
        doc = run(rounds)
    except RuntimeError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
    text = json.dumps(doc, indent=2)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text + "\n")
    typer.echo(text)
