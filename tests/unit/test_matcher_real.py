"""The matcher on the real sweep-trash dataset: the correspondence steers the retrieved behaviour."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.matcher.index import build_index
from services.matcher.matching import Matcher, MatcherConfig


@pytest.fixture(scope="module")
def setup(small_datasets: Path):
    from aba_domain.replay_buffer import ReplayBuffer

    data = small_datasets / "sweep-trash.zarr"
    buf = ReplayBuffer.open(data)
    matcher = Matcher.from_dataset(str(data), index=build_index(data), config=MatcherConfig(lambda_q=None))
    return buf, matcher


def test_correspondence_steers_retrieval_at_the_first_step(setup) -> None:
    buf, m = setup
    eps = buf.attrs["episodes"]
    behaviour = np.array([e["mode_or_category"] for e in eps])
    label = {"paper": "crumpled paper", "mms": "m&ms"}
    agree: dict[str, list[float]] = {"pass": [], "same": [], "swapped": []}
    objects = [e["object"] for e in eps]
    picks = [i for o in ("paper", "mms") for i in [j for j, x in enumerate(objects) if x == o][:2]]
    for ep in picks:  # two paper and two M&Ms episodes; step 0: the proprioception says nothing
        q = buf.episode_slice(ep).start
        images = {c: np.asarray(buf.data[f"img_{c}"][q]) for c in m.index.cameras}
        seg = {c: np.asarray(buf.data[f"seg_{c}"][q]) for c in m.index.cameras}
        own = label[eps[ep]["object"]]
        other = label["mms" if eps[ep]["object"] == "paper" else "paper"]
        for name, text in (("pass", "pass"), ("same", f"match {own} with {own}"),
                           ("swapped", f"match {own} with {other}")):
            r = m.match(images, seg, np.asarray(buf.data["state"][q]), text, top_m=5, exclude=[ep])
            assert len(r.traj_ids) == buf.n_episodes - 1 and ep not in r.traj_ids
            agree[name].append(float((behaviour[r.traj_ids[:5]] == behaviour[ep]).mean()))
    # on a 24-episode dataset (the full one gives 1.0 and 0.0 exactly)
    assert np.mean(agree["same"]) >= 0.8, agree
    assert np.mean(agree["swapped"]) <= 0.2, agree  # "the doritos are M&Ms" retrieves the M&Ms behaviour
    assert np.mean(agree["swapped"]) < np.mean(agree["pass"]) < np.mean(agree["same"]), agree  # proprio alone is mixed
