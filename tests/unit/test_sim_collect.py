"""Data collection: the documented zarr layout, and resuming after an interruption."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import zarr

from aba_domain.catalog import load_catalog
from aba_domain.replay_buffer import ReplayBuffer
from services.sim.collect import collect, resolve_episodes


def test_episode_counts() -> None:
    cat = load_catalog()
    assert resolve_episodes("sweep-trash", None, cat) == {"paper": 100, "mms": 100}  # the shipped checkpoints'
    assert resolve_episodes("object-in-cup", None, cat) == {"pen": 200, "marker": 200}
    assert resolve_episodes("object-in-cup", 5, cat) == {"pen": 3, "marker": 2}
    with pytest.raises(ValueError, match="valid: pen, marker"):
        resolve_episodes("object-in-cup", {"paper": 2}, cat)


def test_collect_layout_and_resume(tmp_path: Path) -> None:
    out = tmp_path / "data"
    # An "interrupted" run: it stops after one finished attempt, leaving no buffer.
    first = collect("sweep-trash", 2, out=out, workers=2, image_size=32, progress=False, max_new_attempts=1,
                    keep_parts=True)
    assert not first.complete and first.new_attempts == 1
    assert not (out / "sweep-trash.zarr").exists()
    parts = sorted((out / "sweep-trash.parts").rglob("*.npz")) + sorted((out / "sweep-trash.parts").rglob("*.fail.json"))
    assert len(parts) == 1
    done_file = parts[0]
    # A worker killed mid-write leaves only a temp file: it must be ignored and removed.
    stray = done_file.parent.parent / "mms" / "000000.tmp.npz"
    stray.parent.mkdir(exist_ok=True)
    stray.write_bytes(b"half an episode")

    second = collect("sweep-trash", 2, out=out, workers=2, image_size=32, progress=False)
    assert second.complete and second.episodes == {"paper": 1, "mms": 1}
    assert second.new_attempts == 1 + sum(second.failed.values())  # the finished attempt was reused
    assert not (out / "sweep-trash.parts").exists()  # consolidated and cleaned up
    assert not stray.exists()

    path = out / "sweep-trash.zarr"
    root = zarr.open_group(str(path), mode="r")
    assert root.metadata.zarr_format == 3
    rb = ReplayBuffer.open(path)
    n = rb.n_steps
    assert rb.n_episodes == 2 and rb.episode_ends.dtype == np.int64 and rb.episode_ends[-1] == n
    assert 60 <= rb.episode_ends[0] <= 80
    shapes = {k: (v.shape, v.dtype) for k, v in rb.data.items()}
    assert shapes == {
        "img_front": ((n, 32, 32, 3), np.uint8), "img_wrist": ((n, 32, 32, 3), np.uint8),
        "seg_front": ((n, 32, 32), np.uint8), "seg_wrist": ((n, 32, 32), np.uint8),
        "state": ((n, 10), np.float32), "action": ((n, 10), np.float32),
    }
    attrs = rb.attrs
    assert attrs["task"] == "sweep-trash" and attrs["image_size"] == 32
    assert attrs["cameras"] == ["front", "wrist"]
    assert attrs["labels"]["0"] == "background" and "crumpled paper" in attrs["labels"].values()
    eps = attrs["episodes"]
    assert [e["condition"] for e in eps] == ["paper", "mms"]
    assert [e["mode_or_category"] for e in eps] == ["recycling", "organic"]
    assert all(e["success"] and set(e["subgoals"]) == {"aligned", "swept"} for e in eps)
    json.dumps(attrs)  # plain JSON
    ep = rb.episode(1)
    assert len(ep["action"]) == rb.episode_ends[1] - rb.episode_ends[0]
    assert np.all(np.isfinite(ep["state"])) and ep["state"][0, 9] < 0.02  # the wiper is held

    # A third call finds the buffer complete and does nothing.
    third = collect("sweep-trash", 2, out=out, workers=2, image_size=32, progress=False)
    assert third.complete and third.new_attempts == 0


def test_extend_keeps_the_old_episodes_and_collects_only_the_new(tmp_path: Path) -> None:
    from aba_domain.replay_buffer import DatasetError

    small = collect("sweep-trash", 2, out=tmp_path / "small", workers=1, image_size=32, progress=False)
    big = collect("sweep-trash", 4, out=tmp_path / "big", workers=2, image_size=32, progress=False,
                  extend=small.path)
    new = big.new_attempts - sum(big.failed.values())
    assert big.complete and big.episodes == {"paper": 2, "mms": 2} and new == 2  # only the 2 extra episodes
    old, grown = ReplayBuffer.open(small.path).load(), ReplayBuffer.open(big.path).load()
    assert next(e["seed"] for e in grown.attrs["episodes"] if e["condition"] == "paper") == \
        old.attrs["episodes"][0]["seed"]
    first = grown.episode_slice(0)
    np.testing.assert_array_equal(grown.action[first], old.action[old.episode_slice(0)])
    # the same collection from scratch gives the same buffer
    fresh = collect("sweep-trash", 4, out=tmp_path / "fresh", workers=2, image_size=32, progress=False)
    assert ReplayBuffer.open(fresh.path).load().fingerprint() == grown.fingerprint()
    with pytest.raises(DatasetError, match="seed"):
        collect("sweep-trash", 4, out=tmp_path / "other", workers=1, image_size=32, progress=False, seed=7,
                extend=small.path)


def test_a_low_grasp_collection_says_so_and_is_extended_only_by_one(tmp_path: Path) -> None:
    from aba_domain.replay_buffer import DatasetError

    low = collect("object-in-cup", 2, out=tmp_path / "low", workers=1, image_size=32, progress=False, grasp="low")
    assert low.complete and ReplayBuffer.open(low.path).attrs["grasp"] == "low"
    centre = collect("object-in-cup", 2, out=tmp_path / "centre", workers=1, image_size=32, progress=False)
    assert "grasp" not in ReplayBuffer.open(centre.path).attrs  # the default leaves earlier datasets' attributes
    with pytest.raises(DatasetError, match="grasp='low'"):
        collect("object-in-cup", 4, out=tmp_path / "mixed", workers=1, image_size=32, progress=False,
                extend=low.path)
    with pytest.raises(ValueError, match="sweep-trash demonstrations have centre"):
        collect("sweep-trash", 2, out=tmp_path / "sweep", progress=False, grasp="low")
