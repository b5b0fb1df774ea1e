"""How a process learns it should stop: SIGTERM/SIGINT recorded as a flag (:class:`StopSignals`).

Shared by a service's :meth:`~aba_runtime.service.Service.run_forever`, its entry point
(``aba_runtime.process``) and the command-line tools that run until Ctrl-C; it lives apart from
both so that neither imports the other for it.
"""

from __future__ import annotations

import signal
from collections.abc import Sequence

__all__ = ["StopSignals"]


class StopSignals:
    """Installs SIGTERM/SIGINT handlers that only record the signal; poll :attr:`received`.

    A handler runs in the main thread between two bytecodes, wherever it is, so it must not take
    a lock: one that calls ``threading.Event.set`` deadlocks when a second signal arrives while the
    first handler holds the event's lock (a launcher's SIGTERM followed by the parent-death
    SIGTERM does that), and the process never exits.
    """

    def __init__(self, signals: Sequence[int] = (signal.SIGTERM, signal.SIGINT)) -> None:
        self.signum = 0
        for sig in signals:
            signal.signal(sig, self._on_signal)

    def _on_signal(self, signum: int, _frame: object) -> None:
        self.signum = signum  # a plain assignment: safe however the handler is nested

    @property
    def received(self) -> bool:
        return self.signum != 0
