"""Segmentation backends (sim labels; cv from RGB alone) and the packed ID mask index."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from aba_domain.mask_index import MaskIndexError, bbox_of, index_from_label_images, load_index
from aba_lab.bench.matcher import dataset_frames, evaluate_segmenter
from services.matcher.colour_model import task_labels
from services.matcher.index import build_index
from services.matcher.segmentation import (
    ColourSegmenter,
    SegmentationError,
    SegmentMap,
    SimSegmenter,
    make_segmenter,
)

TABLE = {0: "background", 1: "table", 2: "robot", 3: "wiper", 4: "mug", 10: "pen", 11: "marker"}

# Measured prompted cv mIoU vs sim masks on these 8 dataset frames (seed 0): sweep-trash 0.81,
# object-in-cup 0.82 (64 frames: 0.83 / 0.83). The test asserts a margin below that.
CV_MIOU_MIN = 0.70


def test_sim_segmenter_masks_and_batch() -> None:
    seg = np.ones((6, 8), dtype=np.uint8)
    seg[0, :] = 0
    seg[2:4, 1:3] = 10
    seg[4, 5:8] = 2
    sm = SimSegmenter(TABLE).segment(np.zeros((6, 8, 3), np.uint8), seg)
    assert set(sm.masks) == {"pen", "robot"}  # background and table are never masks
    assert sm.mask("pen").sum() == 4 and sm.mask("robot").sum() == 3 and not sm.mask("marker").any()
    assert SimSegmenter(TABLE).segment(None, seg, labels=["pen"]).labels == ("pen",)  # type: ignore[arg-type]
    assert np.array_equal(sm.label_image({"pen": 10, "robot": 2}), np.where(np.isin(seg, [10, 2]), seg, 0))
    batch = SimSegmenter(TABLE).segment_batch(np.zeros((2, 6, 8, 3), np.uint8), np.stack([seg, seg]), ["pen"])
    assert batch.shape == (2, 6, 8) and set(np.unique(batch)) == {0, 10}
    with pytest.raises(SegmentationError, match="needs the simulator's segmentation"):
        SimSegmenter(TABLE).segment(np.zeros((6, 8, 3), np.uint8), None)
    with pytest.raises(SegmentationError):
        make_segmenter("grounded-sam", task="sweep-trash")


def test_bbox_and_index_round_trip(tmp_path: Path) -> None:
    ids = np.ones((3, 10, 12), dtype=np.uint8)
    ids[0, 2:5, 3:7] = 10
    ids[1, 6:9, 0:2] = 10
    ids[2, 0, 11] = 11
    box = bbox_of(ids == 10)
    assert box.tolist() == [[3, 2, 6, 4], [0, 6, 1, 8], [-1, -1, -1, -1]]
    index = index_from_label_images({"front": ids, "wrist": ids[::-1].copy()}, TABLE)
    assert index.labels == ["pen", "marker"] and index.nbytes_per_mask == 15
    assert np.array_equal(index.masks([0, 1, 2], "front", "pen"), ids == 10)
    assert np.array_equal(index.masks([0], "wrist", "marker")[0], ids[2] == 11)
    assert index.area[:, 0, 0].tolist() == [12, 6, 0]
    path = index.save(tmp_path / "idx.npz")
    again = load_index(path, expect={"rows": 3})
    assert again.labels == index.labels and np.array_equal(again.bits["wrist"], index.bits["wrist"])
    with pytest.raises(MaskIndexError, match="another dataset"):
        load_index(path, expect={"rows": 4})
    with pytest.raises(KeyError, match="ID labels: pen, marker"):
        index.label_index("pencil")


def test_cv_never_reads_the_segmentation_and_validates_input() -> None:
    rng = np.random.default_rng(0)
    img = np.full((32, 32, 3), (184, 149, 109), np.uint8)  # the wooden table
    img[10:14, 4:28] = (20, 30, 120)  # a dark-blue pen
    s = ColourSegmenter("object-in-cup")
    a = s.segment(img, None, ["pen"])
    b = s.segment(img, rng.integers(0, 15, (32, 32)).astype(np.uint8), ["pen"])
    assert all(np.array_equal(a.mask(k), b.mask(k)) for k in set(a.masks) | set(b.masks))
    assert a.mask("pen")[10:14, 4:28].all() and a.mask("pen").sum() == 4 * 24
    with pytest.raises(SegmentationError):
        s.segment(np.zeros((32, 32), np.uint8))
    assert task_labels("sweep-trash")[:2] == ["robot", "wiper"] and "doritos" in task_labels("sweep-trash")


@pytest.mark.parametrize("task", ["sweep-trash", "object-in-cup"])
def test_cv_masks_on_real_frames(task: str, small_datasets: Path) -> None:
    path = small_datasets / f"{task}.zarr"
    frames = dataset_frames(path, n=8, seed=0)
    report = evaluate_segmenter(ColourSegmenter(task), frames, prompted=True)
    assert report["frames"] == 8
    assert report["miou"] >= CV_MIOU_MIN, report
    # the robot and the fixture are large and well segmented in both views
    for cam in ("front", "wrist"):
        assert report["cameras"][cam]["iou"]["robot"] >= 0.75, report


def test_build_index_from_real_dataset(small_datasets: Path) -> None:
    path = small_datasets / "sweep-trash.zarr"
    from aba_domain.replay_buffer import ReplayBuffer

    index = build_index(path)
    buf = ReplayBuffer.open(path)
    assert len(index) == buf.n_steps and index.labels == ["robot", "wiper", "crumpled paper", "m&ms"]
    rows = np.array([0, 100, buf.n_steps - 1])
    seg = np.asarray(buf.data["seg_wrist"].get_orthogonal_selection((rows,)))
    ids = {v: k for k, v in buf.labels.items()}
    assert np.array_equal(index.masks(rows, "wrist", "wiper"), seg == ids["wiper"])
    sm = SegmentMap.from_label_image(seg[1], buf.labels)
    assert np.array_equal(sm.mask("robot"), index.masks([100], "wrist", "robot")[0])
