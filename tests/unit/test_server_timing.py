"""The server timing attachment (aba_proto.timing): what a service packs, a caller reads back;
anything else reads as None, never an error."""

from __future__ import annotations

import msgpack
import pytest

from aba_proto.timing import pack_service_time, unpack_service_time


@pytest.mark.parametrize("seconds", [0.0, 1e-6, 0.0123456, 12.5])
def test_a_packed_time_reads_back_to_the_microsecond(seconds: float) -> None:
    assert unpack_service_time(pack_service_time(seconds)) == pytest.approx(seconds, abs=5e-7)


def test_a_negative_time_packs_as_zero() -> None:
    assert unpack_service_time(pack_service_time(-1.0)) == 0.0


@pytest.mark.parametrize("raw", [None, b"", b"\xc1", b"not msgpack at all", msgpack.packb([1, 2]),
                                 msgpack.packb({"service_us": -3}), msgpack.packb({"service_us": "12"}),
                                 msgpack.packb({"service_us": True}), msgpack.packb({"other": 5})])
def test_anything_else_reads_as_none(raw: bytes | None) -> None:
    assert unpack_service_time(raw) is None
