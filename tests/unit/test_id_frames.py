"""ID frames: the store's round trip and errors, the front camera's projection against a real
render, and the plan drawn over a frame in its behaviour mode's colour."""

from __future__ import annotations

import numpy as np
import pytest

from aba_domain.id_frames import (
    ID_FRAMES_FILE,
    IdFramesError,
    IdFrameStore,
    encode_frames,
    mode_colour,
    save_id_frames,
)
from services.sim.env import AbaSimEnv
from services.sim.scene import front_projection

SIZE = 96


def _frames(n: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    base = np.zeros((n, SIZE, SIZE, 3), np.uint8)
    for i in range(n):  # smooth images (WebP is lossy): a flat colour per row and a square
        base[i] = rng.integers(40, 200, 3)
        base[i, 30:60, 30:60] = (250, 250, 250)
    return base


def test_store_round_trip_and_rows(tmp_path) -> None:
    imgs = _frames(5)
    data, offsets = encode_frames(imgs)
    assert offsets[0] == 0 and offsets[-1] == len(data) and len(offsets) == 6
    assert len(data) < imgs.nbytes / 10  # compressed: this is what lets the frames ship
    save_id_frames(tmp_path / ID_FRAMES_FILE, data, offsets, front_projection(SIZE), {"rows": 5})
    store = IdFrameStore(tmp_path, expect_rows=5)
    assert len(store) == 5
    for i in range(5):
        got = store.image(i)
        assert got.shape == (SIZE, SIZE, 3) and got.dtype == np.uint8
        assert np.abs(got.astype(int) - imgs[i]).mean() < 6  # lossy, but the same picture
    with pytest.raises(IdFramesError, match="no row 5"):
        store.image(5)
    with pytest.raises(IdFramesError, match="5 frames for 7 rows"):
        IdFrameStore(tmp_path, expect_rows=7)


def test_store_errors_name_the_file(tmp_path) -> None:
    with pytest.raises(IdFramesError, match="aba bank"):
        IdFrameStore(tmp_path)
    data, offsets = encode_frames(_frames(2))
    save_id_frames(tmp_path / ID_FRAMES_FILE, data, offsets + 1, front_projection(SIZE), {})
    with pytest.raises(IdFramesError, match="malformed"):
        IdFrameStore(tmp_path)


@pytest.mark.parametrize("task, condition, label", [("object-in-cup", "pen", "mug"),
                                                      ("sweep-trash", "paper", "wiper")])
def test_projection_lands_on_the_rendered_object(task: str, condition: str, label: str) -> None:
    """The projected centre of an object's geoms lies within 3 px of its mask's centroid in the
    front camera's segmentation, so a drawn plan sits where the robot is in the picture."""
    env = AbaSimEnv(task, condition, image_size=SIZE)
    try:
        obs, _ = env.reset(seed=3)
        lid = next(i for i, n in env.labels.items() if n == label)
        seg = obs["segmentation"]["front"]
        vs, us = np.nonzero(seg == lid)
        assert len(us) > 4, f"{label} not in view"
        geoms = np.nonzero(env.scene.geom_label == lid)[0]
        centre = env.sim.data.geom_xpos[geoms].mean(axis=0)
        uvw = front_projection(SIZE) @ np.r_[centre, 1.0]
        uv = uvw[:2] / uvw[2]
        assert np.hypot(uv[0] - us.mean(), uv[1] - vs.mean()) < 3.0
    finally:
        env.close()


def test_plans_are_drawn_in_their_mode_colour(tmp_path) -> None:
    from aba.video import IdFrames

    grey = np.full((1, SIZE, SIZE, 3), 128, np.uint8)
    data, offsets = encode_frames(grey)
    save_id_frames(tmp_path / ID_FRAMES_FILE, data, offsets, front_projection(SIZE), {"rows": 1})
    frames = IdFrames(tmp_path, "object-in-cup")
    frames._store = IdFrameStore(tmp_path)
    # a path across the table in front of the robot (m), 16 steps
    path = np.linspace([0.45, -0.15, 0.05], [0.55, 0.15, 0.10], 16)
    frames._plans = np.concatenate([path, np.zeros((16, 7))], axis=1)[None]
    plain = frames._store.image(0)
    drawn = [frames._with_plan(plain, 0, m) for m in (0, 1)]
    for m, img in enumerate(drawn):
        changed = np.abs(img.astype(int) - plain).sum(axis=2) > 60
        assert changed.sum() > 30  # a visible line
        mean = img[changed].mean(axis=0)
        assert np.argmax(mean) == int(np.argmax(mode_colour(m)))  # in the mode's own colour
    assert not np.array_equal(drawn[0], drawn[1])
