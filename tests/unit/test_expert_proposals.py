"""Proposals: mask shape statistics, the ID profile from the shipped mask index, a proposal for
an object a user's catalogue adds (rendered by the real simulator), none on weak evidence, and
the oracle's confirm-proposals mode."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from aba_domain.catalog import labels_in_view
from aba_domain.mask_index import index_from_label_images
from aba_proto import FeedbackRequest
from services.expert import proposals
from services.expert.oracle import OracleExpert, load_correspondences
from services.expert.proposals import (
    COLOUR_STATS,
    MIN_CONFIDENCE,
    SHAPE_STATS,
    STATS,
    IdProfile,
    ProfileError,
    Proposal,
    Proposer,
    appearance_distance,
    colour_stats,
    label_similarity,
    mask_stats,
    object_stats,
    propose,
)

from ..conftest import CKPT
from ..support import feedback_request

USER_TOML = """
[objects.crayon]
label = "crayon"
task = "object-in-cup"
mode = "upright"
mass = 0.008
friction = [1.0, 0.005, 0.0005]
parts = [
  { shape = "cylinder", size = [0.0045, 0.062], euler = [0, 90, 0], rgba = [0.15, 0.55, 0.20, 1] },
  { shape = "cone", size = [0.0045, 0.008], pos = [-0.070, 0.0, 0.0], euler = [0, -90, 0], rgba = [0.1, 0.45, 0.15, 1] },
]

[objects.glue-stick]
label = "glue stick"
task = "object-in-cup"
mode = "flat"
mass = 0.015
friction = [1.0, 0.005, 0.0005]
parts = [
  { shape = "cylinder", size = [0.0110, 0.030], euler = [0, 90, 0], rgba = [0.95, 0.85, 0.2, 1] },
]

[objects.tray]
label = "paper tray"
task = "object-in-cup"
mode = "flat"
mass = 0.05
friction = [1.0, 0.005, 0.0005]
parts = [
  { shape = "box", size = [0.06, 0.06, 0.004], rgba = [0.3, 0.3, 0.9, 1] },
]

[conditions.crayon]
task = "object-in-cup"
object = "crayon"
split = "ood"

[conditions.glue-stick]
task = "object-in-cup"
object = "glue-stick"
split = "ood"

[conditions.tray]
task = "object-in-cup"
object = "tray"
split = "ood"
"""


def test_mask_stats_of_a_bar_and_a_scatter() -> None:
    bar = np.zeros((40, 40), bool)
    bar[10:12, 5:35] = True  # 30 × 2 pixels
    length, width, elong, area, pieces = mask_stats(bar)  # type: ignore[misc]
    assert abs(length - 30) < 1 and abs(width - 2) < 0.5 and elong > 10 and area == 60 and pieces == 1
    dots = np.zeros((40, 40), bool)
    dots[5:7, 5:7] = dots[20:22, 30:32] = dots[33:35, 8:10] = True
    assert mask_stats(dots)[STATS.index("pieces")] == 3  # type: ignore[index]
    assert mask_stats(np.zeros((8, 8), bool)) is None  # nothing in view says nothing


def test_colour_stats_are_the_saturation_and_value_of_the_masked_pixels_only() -> None:
    rgb = np.zeros((10, 10, 3), np.uint8)
    rgb[:5] = (250, 250, 245)  # white paper
    rgb[5:] = (220, 30, 30)  # a red sweet
    top = np.zeros((10, 10), bool)
    top[:5] = True
    sat, val = colour_stats(rgb, top)
    assert sat < 10 and val >= 245
    sat, val = colour_stats(rgb, ~top)
    assert sat > 200 and 215 <= val <= 225
    s = object_stats(top, rgb)
    assert s is not None and s.shape == (len(STATS),) and np.isfinite(s).all()
    no_image = object_stats(top)
    assert no_image is not None and np.isnan(no_image[len(SHAPE_STATS):]).all() and len(COLOUR_STATS) == 2


def test_a_profile_from_demonstrations_has_colour_and_survives_a_round_trip(small_datasets: Path,
                                                                            tmp_path: Path) -> None:
    profile = IdProfile.from_dataset(small_datasets / "sweep-trash.zarr", max_rows=400)
    assert sorted(profile.labels) == ["crumpled paper", "m&ms"] and profile.has_colour
    sat = STATS.index("saturation")
    assert np.median(profile.stats["m&ms"]["front"][:, sat]) > 3 * np.median(profile.stats["crumpled paper"]["front"][:, sat])
    assert all(len(profile.steps[lb][c]) == len(profile.stats[lb][c]) for lb in profile.labels for c in ("front", "wrist"))
    back = IdProfile.load(profile.save(tmp_path / "p.npz"), "sweep-trash")
    assert back.labels == profile.labels and back.has_colour
    np.testing.assert_allclose(back.stats["m&ms"]["wrist"], profile.stats["m&ms"]["wrist"], rtol=1e-6)
    with pytest.raises(ProfileError, match="not 'object-in-cup'"):
        IdProfile.load(tmp_path / "p.npz", "object-in-cup")
    with pytest.raises(ProfileError, match="not found"):
        IdProfile.load(tmp_path / "nothing.npz")


def test_the_cli_refuses_a_dataset_the_checkpoint_was_not_trained_on(small_datasets: Path, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from aba.cli.main import app

    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    meta = json.loads((CKPT / "sweep-trash" / "config.json").read_text())
    meta["extra"]["dataset_path"] = str(tmp_path / "gone.zarr")  # its training data is not on this machine
    (ckpt / "config.json").write_text(json.dumps(meta))
    r = CliRunner().invoke(app, ["bank", "--task", "sweep-trash", "--ckpt", str(ckpt), "--data", str(small_datasets)])
    assert r.exit_code == 2 and "is not the data" in r.output and not (ckpt / "proposal-profile.npz").exists()
    assert not (ckpt / "embedding_bank.npz").exists()  # refused before anything was built
    r = CliRunner().invoke(app, ["bank", "--task", "nowhere", "--ckpt", str(ckpt)])
    said = " ".join(w for w in r.output.split() if w != "│")  # the words, out of rich's box
    assert r.exit_code == 2 and "is a checkpoint of 'sweep-trash', not 'nowhere'" in said


def _synthetic_profile(alike: bool = False) -> IdProfile:
    """ID frames of a long thin 'pen' and a short fat 'marker' (rows 0-9 and 10-19); ``alike``:
    the marker is drawn like the pen."""
    table = {0: "background", 1: "pen", 2: "marker"}
    ids = np.zeros((20, 32, 32), np.uint8)
    for i in range(10):
        ids[i, 10:12, 2 + i % 3: 28 + i % 3] = 1
        if alike:
            ids[10 + i, 10:12, 2 + i % 3: 28 + i % 3] = 2
        else:
            ids[10 + i, 8:14, 10 + i % 3: 26 + i % 3] = 2
    index = index_from_label_images({"front": ids}, table)
    return IdProfile.from_index("object-in-cup", index, np.arange(20))


def _request(mask: np.ndarray, label: str, task: str = "object-in-cup") -> FeedbackRequest:
    seg = mask.astype(np.uint8) * 3
    names = ["background", "pen", "marker", label]
    return FeedbackRequest("r", "e", 0, task, "no-description", images={"front": np.zeros((*mask.shape, 3), np.uint8)},
                           segmentation={"front": seg}, label_names=names, labels=[label])


def test_propose_pairs_by_shape_and_says_nothing_on_weak_evidence() -> None:
    profile = _synthetic_profile()
    thin = np.zeros((32, 32), bool)
    thin[20:22, 3:28] = True
    p = propose("object-in-cup", _request(thin, "twig"), profile)
    assert isinstance(p, Proposal) and p.text == "match twig with pen" and p.id_object == "pen" and p.confidence > 0.9
    fat = np.zeros((32, 32), bool)
    fat[4:10, 8:24] = True
    assert propose("object-in-cup", _request(fat, "cork"), profile).id_object == "marker"  # type: ignore[union-attr]
    # two ID objects it resembles equally: no proposal rather than a guess
    assert propose("object-in-cup", _request(thin, "twig"), _synthetic_profile(alike=True)) is None
    blob = np.zeros((32, 32), bool)
    blob[2:30, 2:30] = True  # resembles neither
    assert propose("object-in-cup", _request(blob, "plate"), profile) is None
    assert propose("object-in-cup", _request(np.zeros((32, 32), bool), "ghost"), profile) is None  # not in view
    assert propose("sweep-trash", _request(thin, "twig", "sweep-trash"), profile) is None  # another task's profile
    # an ID object in an OOD scene: the identity
    assert propose("object-in-cup", _request(thin, "pen"), profile).text == "match pen with pen"  # type: ignore[union-attr]
    # an ID object beside a novel one: the proposal is about the novel one
    both = _request(thin, "twig")
    seg = both.segmentation["front"].copy()  # type: ignore[index]
    seg[4:10, 8:24] = 1  # a pen-labelled blob as well
    both = FeedbackRequest("r", "e", 0, both.task, both.reason, images=both.images, segmentation={"front": seg},
                           label_names=both.label_names, labels=["pen", "twig"])
    assert propose("object-in-cup", both, profile).ood_object == "twig"  # type: ignore[union-attr]


def _coloured(mask: np.ndarray, rgb: tuple[int, int, int]) -> np.ndarray:
    img = np.full((*mask.shape, 3), 90, np.uint8)  # a grey-brown table
    img[mask] = rgb
    return img


def test_colour_ranks_id_objects_alike_in_shape_and_a_novel_colour_alone_rules_nothing_out() -> None:
    """Two ID objects of one shape, white paper and red sweets: a grey scatter of that shape is
    ranked nearer the paper, an orange one nearer the sweets; a novel colour on a known shape still
    gets a ranking, a novel shape does not. Colour alone (at most ``COLOUR_MAX_Z`` deviations a
    statistic) is weak evidence: it ranks without reaching a confident proposal."""
    blob = np.zeros((32, 32), bool)
    blob[10:16, 10:18] = True
    rows = {name: np.array([object_stats(np.roll(blob, k, axis=1), _coloured(np.roll(blob, k, axis=1), rgb))
                            for k in range(8)]) for name, rgb in (("paper", (245, 245, 240)), ("sweets", (200, 30, 40)))}
    profile = IdProfile("sweep-trash", {lb: {"front": r} for lb, r in rows.items()},
                        {lb: {"front": np.arange(8)} for lb in rows})
    assert profile.has_colour

    def ask(mask: np.ndarray, rgb: tuple[int, int, int], label: str, least: float = 0.0) -> Proposal | None:
        req = FeedbackRequest("r", "e", 0, "sweep-trash", "no-description", images={"front": _coloured(mask, rgb)},
                              segmentation={"front": mask.astype(np.uint8) * 3},
                              label_names=["background", "paper", "sweets", label], labels=[label])
        return propose("sweep-trash", req, profile, min_confidence=least)

    assert ask(blob, (185, 185, 190), "tacks", least=0.75) is None  # colour alone: not confident
    assert ask(blob, (185, 185, 190), "tacks").id_object == "paper"  # type: ignore[union-attr]
    assert ask(blob, (240, 140, 20), "chips").id_object == "sweets"  # type: ignore[union-attr]
    assert ask(blob, (20, 20, 20), "coal") is not None  # a colour neither has: still the nearer one
    bar = np.zeros((32, 32), bool)
    bar[15:16, 1:31] = True
    assert ask(bar, (245, 245, 240), "string") is None  # a shape neither has: no proposal


def test_label_similarity() -> None:
    assert label_similarity("crumpled napkin", "crumpled paper") > label_similarity("crumpled napkin", "m&ms") == 0
    assert label_similarity("pencil", "pen") > label_similarity("pencil", "marker")
    assert label_similarity("pen", "Pen") == 1.0


@pytest.fixture(scope="module")
def cup_profile() -> IdProfile:
    return IdProfile.from_checkpoint(CKPT / "object-in-cup", "object-in-cup")


def _scene_request(condition: str, catalog: Path, steps: int = 8) -> FeedbackRequest:
    """The question a rollout of ``condition`` asks, from the real simulator's images and segmentation."""
    from services.sim.env import AbaSimEnv

    env = AbaSimEnv("object-in-cup", condition, catalog=[catalog])
    try:
        obs, _ = env.reset(seed=5200)
        demo = env.demonstrator()
        for _ in range(steps):
            obs, *_ = env.step(demo.act())
        names = [env.labels[i] for i in range(len(env.labels))]
        return FeedbackRequest("r", "e", steps, "object-in-cup", "no-description", images=obs["images"],
                               segmentation=obs["segmentation"], label_names=names,
                               labels=labels_in_view(obs["segmentation"], env.labels))
    finally:
        env.close()


@pytest.mark.parametrize(("condition", "label", "expected"), [
    ("crayon", "crayon", "pen"), ("glue-stick", "glue stick", "marker"), ("tray", "paper tray", None)])
def test_an_object_a_user_catalogue_adds_gets_a_proposal(tmp_path: Path, cup_profile: IdProfile, condition: str,
                                                         label: str, expected: str | None) -> None:
    f = tmp_path / "user.toml"
    f.write_text(USER_TOML)
    req = _scene_request(condition, f)
    assert label in req.labels
    p = propose("object-in-cup", req, cup_profile)
    if expected is None:  # a flat square tray looks like neither the pen nor the marker
        assert p is None
    else:
        assert p is not None and p.text == f"match {label} with {expected}" and MIN_CONFIDENCE <= p.confidence <= 1, p


def test_proposer_without_files_proposes_nothing(tmp_path: Path) -> None:
    proposer = Proposer(tmp_path)
    thin = np.zeros((32, 32), bool)
    thin[20:22, 3:28] = True
    assert proposer.propose(_request(thin, "twig")) is None
    assert proposer.profile("../../etc") is None  # a task name from the wire is never a path


def test_oracle_confirms_only_proposals_matching_its_file() -> None:
    oracle = OracleExpert(load_correspondences(), confirm_proposals=True)
    req = feedback_request("object-in-cup", ["pencil"])
    right = Proposal("match pencil with pen", "pencil", "pen", 0.9, "")
    wrong = Proposal("match pencil with marker", "pencil", "marker", 0.9, "")
    assert oracle.answer(req, right) == "match pencil with pen" and oracle.confirmed == 1
    assert oracle.answer(feedback_request("object-in-cup", ["pencil"], episode="e2"), wrong) == "match pencil with pen"
    assert oracle.rejected == 1
    assert oracle.accepts("object-in-cup", Proposal("match pen with pen", "pen", "pen", 1.0, ""))
    assert not oracle.accepts("object-in-cup", Proposal("match cork with marker", "cork", "marker", 1.0, ""))
    # without the mode the proposal is ignored (the oracle says its own lines)
    plain = OracleExpert(load_correspondences())
    assert plain.answer(feedback_request("sweep-trash", ["thumb tacks"]),
                        Proposal("match thumb tacks with m&ms", "thumb tacks", "m&ms", 0.9, "")) == \
        "match thumb tacks with crumpled paper"


def test_oracle_refines_from_the_description_in_force() -> None:
    """A description the gateway's memory gave already says the first line: asked to refine, the
    oracle adds the next one, and with nothing left to add says the same again."""
    oracle = OracleExpert(load_correspondences())
    lines = load_correspondences().objects["battery"].say
    req = feedback_request("object-in-cup", ["battery"], description=lines[0])
    assert oracle.answer(req) == "\n".join(lines[:2])
    full = feedback_request("object-in-cup", ["battery"], description="\n".join(lines), episode="e3")
    assert oracle.answer(full) == "\n".join(lines)


def test_colour_is_compared_on_its_own_scale_not_in_log_units() -> None:
    """A light grey object is near a white ID object that never varies (saturation 17 of 255 is
    a small step from 0), and far from a saturated one: in log units the grey would lie 19
    deviations from the white."""
    shape = [5.0, 4.0, 1.25, 18.0, 1.0]
    white = {"front": np.tile([*shape, 0.0, 255.0], (50, 1))}
    red = {"front": np.tile([*shape, 220.0, 250.0], (50, 1))}
    steps = {"front": np.arange(50)}
    grey = {"front": np.array([*shape, 17.0, 240.0])}
    near, far = (appearance_distance(grey, ref, steps, 0) for ref in (white, red))
    assert near is not None and far is not None and near < 0.2 < far


def test_a_coloured_object_of_the_white_objects_shape_is_paired_by_shape(monkeypatch: pytest.MonkeyPatch) -> None:
    """White paper and coloured sweets, the sweets a larger blob: a blue blob of the paper's shape
    has the sweets' kind of colour. Colour counts at most ``COLOUR_MAX_Z`` deviations, so the shape
    decides; uncapped, the paper's constant whiteness puts the blue 10 deviations away, and colour
    alone decides."""
    small, large = np.zeros((32, 32), bool), np.zeros((32, 32), bool)
    small[10:16, 10:18] = True
    large[10:17, 9:20] = True
    rows = {"paper": [object_stats(np.roll(small, k, 1), _coloured(np.roll(small, k, 1), (245, 245, 240 - k)))
                      for k in range(8)],
            "sweets": [object_stats(np.roll(large, k, 1), _coloured(np.roll(large, k, 1), (200, 30 + 10 * k, 40)))
                       for k in range(8)]}
    profile = IdProfile("sweep-trash", {lb: {"front": np.array(r)} for lb, r in rows.items()},
                        {lb: {"front": np.arange(8)} for lb in rows})
    req = FeedbackRequest("r", "e", 0, "sweep-trash", "no-description", images={"front": _coloured(small, (30, 80, 210))},
                          segmentation={"front": small.astype(np.uint8) * 3},
                          label_names=["background", "paper", "sweets", "bottle cap"], labels=["bottle cap"])
    p = propose("sweep-trash", req, profile)
    assert p is not None and p.id_object == "paper" and p.confidence >= MIN_CONFIDENCE, p
    monkeypatch.setattr(proposals, "COLOUR_MAX_Z", float("inf"))
    q = propose("sweep-trash", req, profile, min_confidence=0.0)
    assert q is not None and q.id_object == "sweets", q
