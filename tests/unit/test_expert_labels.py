"""What the expert is told is in view: the simulator's labels, whichever backend the matcher uses."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from aba.loop.episode import AbaConfig, EpisodeRecord
from aba.loop.intervention import Intervention
from aba_domain import methods
from aba_domain.catalog import default_catalog, labels_in_view
from aba_proto import MatchReply, Observation

CAT = default_catalog()


def _obs(labels: list[str], segmentation: bool = True) -> Observation:
    seg = np.zeros((8, 8), np.uint8)
    seg[0, :] = CAT.label_id("robot")
    seg[1, :] = CAT.label_id("mug")
    for i, lb in enumerate(labels):
        seg[2 + i, :] = CAT.label_id(lb)
    img = np.zeros((8, 8, 3), np.uint8)
    return Observation("e", 0, 0.0, proprio=np.zeros(10, np.float32), images={"front": img, "wrist": img},
                       segmentation={"front": seg, "wrist": np.zeros_like(seg)} if segmentation else None)


def _reply(labels: list[str]) -> MatchReply:
    n = 3
    z = np.zeros(n, np.int32)
    return MatchReply("r", "matcher-0", traj_ids=z, steps=z, scores=np.zeros(n, np.float32), mode_labels=z,
                      proprio_dist=np.zeros(n, np.float32), top_m=1, labels=labels)


TABLE = [CAT.labels()[i] for i in range(len(CAT.labels()))]  # the sim's label table, as its reset sends it


def _intervention(name_scene: bool, label_names: list[str] = TABLE) -> Intervention:
    rec = EpisodeRecord(task="object-in-cup", condition="pen", method="aba", seed=0, subgoals={}, subgoal_names={},
                        success=False, steps=0)
    pool = SimpleNamespace(retries=0)
    return Intervention("object-in-cup", methods.get("aba-cv"), "e", AbaConfig(), pool,  # type: ignore[arg-type]
                        None, rec, name_scene=name_scene, label_names=label_names)


def test_labels_in_view_names_objects_not_scenery() -> None:
    obs = _obs(["pen"])
    assert labels_in_view(obs.segmentation, CAT.labels()) == ["pen"]
    assert labels_in_view(_obs([]).segmentation, CAT.labels()) == []
    assert labels_in_view(None, CAT.labels()) == []


def test_the_expert_hears_what_is_in_view_not_the_matchers_guess() -> None:
    """cv segmented the pen as a jenga block; a person watching sees a pen (the oracle answers
    about the object it is told of, so this decides whether it pairs the right objects)."""
    inter = _intervention(True)
    assert inter.labels_for_expert(_obs(["pen"]), _reply(["jenga block"])) == ["pen"]
    # no segmentation (e.g. a real robot), not naming the scene, or no label table: the matcher's labels
    assert inter.labels_for_expert(_obs(["pen"], segmentation=False), _reply(["jenga block"])) == ["jenga block"]
    assert _intervention(False).labels_for_expert(_obs(["pen"]), _reply(["jenga block"])) == ["jenga block"]
    assert _intervention(True, []).labels_for_expert(_obs(["pen"]), _reply(["jenga block"])) == ["jenga block"]
