"""``aba bench aba``: latency and throughput of the ABA core on this machine.

The parts: ``common`` (names, statistics, progress), ``machine`` (CPU and process accounting
through psutil), ``queries`` (the OOD observations and requests), ``inprocess`` (detector and
matcher called directly), ``system`` (the same through the launched services), ``pool``
(matcher-pool throughput rounds), ``report`` (``run_benchmark``, the targets) and ``cli`` (the
typer command).
"""

from aba_lab.bench.aba.cli import command
from aba_lab.bench.aba.machine import wait_until_quiet
from aba_lab.bench.aba.report import run_benchmark

__all__ = ["command", "run_benchmark", "wait_until_quiet"]
