"""A user's own object end to end, as a user runs it: `aba up --catalog FILE --expert-file FILE`,
then `aba rollout --connect … --condition <new>` with ABA. The controller needs no catalogue: the
sim's first observation names its labels. A condition the running sim lacks is refused with what
to do. Real services on 127.0.0.1 (a free port and namespace); only the processes started here
are stopped, by their pid."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import uuid

from aba_runtime.transport import free_port, tcp_endpoint

from ..conftest import ROOT
from ..support import until

EXAMPLE = ROOT / "docs" / "examples" / "screwdriver"
ABA = [sys.executable, "-m", "aba"]


def test_a_users_object_runs_through_aba_up_and_rollout_connect() -> None:
    port, ns = free_port(), f"t{uuid.uuid4().hex[:8]}"
    up = subprocess.Popen([*ABA, "up", "--port", str(port), "--namespace", ns, "--catalog", str(EXAMPLE / "catalog.toml"),
                           "--expert-file", str(EXAMPLE / "expert.toml"), "--expert-timeout", "120", "--timeout", "120"],
                          cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    lines: list[str] = []
    try:
        assert up.stdout is not None
        until("aba up ready", lambda: (lines.append(up.stdout.readline()) or "all services up" in lines[-1]
                                       or up.poll() is not None), 180)
        assert up.poll() is None, "".join(lines)[-3000:]
        connect = ["--connect", tcp_endpoint("127.0.0.1", port), "--namespace", ns]
        res = subprocess.run([*ABA, "rollout", *connect, "--task", "object-in-cup", "--condition", "screwdriver",
                              "--method", "aba", "--episodes", "1", "--seed", "7100", "--json"],
                             cwd=ROOT, capture_output=True, text=True, timeout=300)
        assert res.returncode == 0, res.stderr[-3000:]
        [ep] = json.loads(res.stdout)["episodes"]
        assert ep["success"], ep
        asked = [d for d in ep["descriptions"] if d["expert"] == "oracle"]
        assert asked and asked[0]["text"].startswith("match screwdriver with pen")  # told what is in view
        missing = subprocess.run([*ABA, "rollout", *connect, "--task", "object-in-cup", "--condition", "wrench"],
                                 cwd=ROOT, capture_output=True, text=True, timeout=120)
        said = " ".join(missing.stdout.split() + missing.stderr.split())
        assert missing.returncode == 1 and "unknown condition 'wrench'" in said and "--catalog FILE" in said, said
    finally:
        if up.poll() is None:
            os.killpg(up.pid, signal.SIGINT)  # the group this test started: aba up and its services
            up.wait(60)
