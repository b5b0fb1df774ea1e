"""The low-latency hold (aba_runtime.latency): the PM QoS request written as the kernel reads it
(a native 32-bit integer), held while open, released on close; a device that cannot be written
is a clear LatencyError. A plain file stands in for /dev/cpu_dma_latency."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest

from aba_runtime.latency import CpuLatencyHold, LatencyError


def test_the_request_is_written_and_held_until_closed(tmp_path: Path) -> None:
    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    with CpuLatencyHold(0, device=dev) as hold:
        assert hold.held and struct.unpack("i", dev.read_bytes()) == (0,)
    assert not hold.held
    hold.close()  # twice: harmless
    with CpuLatencyHold(20, device=dev):
        assert struct.unpack("i", dev.read_bytes()[-4:]) == (20,)


def test_an_unusable_device_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(LatencyError, match="does not exist"):
        CpuLatencyHold(device=tmp_path / "missing").open()
    with pytest.raises(LatencyError, match=str(tmp_path)):
        CpuLatencyHold(device=tmp_path).open()  # a directory
    with pytest.raises(ValueError, match="CPU latency"):
        CpuLatencyHold(-1)
