"""``load_npz(..., mapped=...)``: large arrays read as read-only maps of one cached uncompressed
copy per artefact, so that the processes reading it share its pages; a damaged copy is written
again, and where no cache can be written the arrays are read into memory as before."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from aba_domain.npz import load_npz, save_npz


def _artefact(tmp_path: Path) -> tuple[Path, np.ndarray]:
    bits = np.random.default_rng(0).integers(0, 255, (50, 3, 40), dtype=np.uint8)
    return save_npz(tmp_path / "masks.npz", {"bits_front": bits, "area": np.arange(50)}, {"v": 1}), bits


def test_mapped_arrays_share_one_cached_copy(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ABA_CACHE", str(tmp_path / "cache"))
    path, bits = _artefact(tmp_path)
    _, first, meta = load_npz(path, "test artefact", ValueError, mapped=("bits_*",))
    assert meta == {"v": 1} and isinstance(first["bits_front"], np.memmap)
    assert not isinstance(first["area"], np.memmap)  # only what was asked for
    np.testing.assert_array_equal(first["bits_front"], bits)
    assert not first["bits_front"].flags.writeable
    (copy,) = (tmp_path / "cache" / "mapped").glob("*/bits_front.npy")
    stamp = copy.stat().st_mtime_ns
    _, second, _ = load_npz(path, "test artefact", ValueError, mapped=("bits_*",))
    np.testing.assert_array_equal(second["bits_front"], bits)
    assert copy.stat().st_mtime_ns == stamp  # read from the copy, not written again

    copy.write_bytes(b"not an array")  # a damaged copy: written again from the artefact
    _, third, _ = load_npz(path, "test artefact", ValueError, mapped=("bits_*",))
    np.testing.assert_array_equal(third["bits_front"], bits)
    assert isinstance(third["bits_front"], np.memmap)


def test_without_a_writable_cache_the_arrays_are_read_into_memory(tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    monkeypatch.setenv("ABA_CACHE", str(blocker))  # a file where the folder should be
    path, bits = _artefact(tmp_path)
    _, arrays, _ = load_npz(path, "test artefact", ValueError, mapped=("bits_*",))
    assert not isinstance(arrays["bits_front"], np.memmap)
    np.testing.assert_array_equal(arrays["bits_front"], bits)
