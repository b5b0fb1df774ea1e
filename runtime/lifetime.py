"""Child processes that end with their parent: Linux's parent-death signal.

``PR_SET_PDEATHSIG`` asks the kernel to send a signal to this process when the *thread* that
created it ends (for a process started from the main thread: when the parent process ends), so a
killed launcher or collector leaves no orphans behind. Two ways in:

* :func:`set_pdeathsig` — a ``preexec_fn`` for :class:`subprocess.Popen` (runs between fork and
  exec: call :func:`load_prctl` first, in the parent, since the child must not ``dlopen``);
* :func:`die_with_parent` — an ``initializer`` for a multiprocessing pool worker, which also exits
  at once when its parent is already gone (the race between its start and the request).

Elsewhere than Linux both do nothing.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
from collections.abc import Callable

_PR_SET_PDEATHSIG = 1
_prctl: Callable[..., int] | None = None


def load_prctl() -> None:
    """Resolve libc's ``prctl`` once, in the parent (nothing happens where there is none)."""
    global _prctl
    if _prctl is None:
        with contextlib.suppress(OSError, AttributeError):
            _prctl = ctypes.CDLL("libc.so.6", use_errno=True).prctl


def set_pdeathsig() -> None:
    """``preexec_fn``: SIGTERM this child when its parent's creating thread ends."""
    if _prctl is not None:
        _prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


def die_with_parent(parent_pid: int) -> None:
    """Pool ``initializer`` (pass ``os.getpid()`` of the parent): SIGTERM this worker when the
    parent ends; exit now if it already has."""
    load_prctl()
    set_pdeathsig()
    if os.getppid() != parent_pid:
        os._exit(1)
