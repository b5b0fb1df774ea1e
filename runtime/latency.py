"""Low-latency mode: keep the CPUs out of deep idle states while the system runs.

Linux's PM QoS interface: while a process holds ``/dev/cpu_dma_latency`` open with a 32-bit
value written to it, no CPU enters an idle state whose exit latency exceeds that many µs (0: the
CPUs poll instead of halting). Real-time robot PCs run this way (``cyclictest`` does the same by
default). It matters most where processes hand work to each other and sleep in between, as the
services do: waking from a deep idle state is part of every round trip after a pause
(``aba bench stack --low-latency`` measures the loop with the CPUs held).

The price: idle CPUs spin rather than halt (power, and on a shared host, cycles the host could
give to others), so it is opt-in (``aba up --low-latency``, ``aba bench stack --low-latency``),
needs write access to the device (root, usually), and lasts exactly as long as the hold.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path
from types import TracebackType

DEVICE = Path("/dev/cpu_dma_latency")


class LatencyError(RuntimeError):
    """The CPU latency could not be held (no such device, no permission)."""


class CpuLatencyHold:
    """Holds the CPUs' wake-up latency at ``max_us`` µs (0 ≤ max_us ≤ 2**31-1) while open; a
    context manager. ``device`` is for tests (any writable file stands in for the device)."""

    def __init__(self, max_us: int = 0, device: Path = DEVICE) -> None:
        if not 0 <= max_us <= 2**31 - 1:
            raise ValueError(f"CPU latency must be in [0, {2**31 - 1}] µs, not {max_us}")
        self.max_us, self.device = max_us, device
        self._fd: int | None = None

    def open(self) -> CpuLatencyHold:
        """Start holding; :class:`LatencyError` (saying why) where the device cannot be written."""
        try:
            fd = os.open(self.device, os.O_WRONLY)
        except FileNotFoundError:
            raise LatencyError(f"{self.device} does not exist: this kernel has no PM QoS interface") from None
        except PermissionError:
            raise LatencyError(f"{self.device} is not writable by this user (it needs root, or a udev rule "
                               "giving your group write access)") from None
        except OSError as exc:
            raise LatencyError(f"{self.device}: {exc.strerror or exc}") from None
        try:
            os.write(fd, struct.pack("i", self.max_us))
        except OSError as exc:
            os.close(fd)
            raise LatencyError(f"writing {self.device}: {exc}") from None
        self._fd = fd
        return self

    @property
    def held(self) -> bool:
        return self._fd is not None

    def close(self) -> None:
        """Stop holding (the kernel drops the request with the file); closing twice is harmless."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> CpuLatencyHold:
        return self.open()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
