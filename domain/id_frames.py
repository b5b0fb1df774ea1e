"""The ID frames' format: the front camera's image of every ID dataset row (the embedding bank's
rows), small enough to ship with a checkpoint, so a person sees in colour what the robot
retrieved; and the front camera's projection, to draw a plan's path over a frame.

File ``<ckpt_dir>/id-frames.npz``: ``data`` (B,) uint8, every row's WebP image one after another,
``offsets`` (N + 1,) int64 (row i is ``data[offsets[i]:offsets[i + 1]]``), ``projection`` (3, 4)
float64 (world point in metres, homogeneous → pixel (u/w, v/w) of an image of ``image_size``²) and
a JSON ``meta`` (rows, image size, WebP quality, the dataset's fingerprint). Built by ``aba bank``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from aba_domain.npz import load_npz, save_npz

ID_FRAMES_FILE = "id-frames.npz"
#: WebP quality of the stored frames: at 96² a frame takes about half a kilobyte, so the ID frames
#: of a 40 000-row dataset stay under 20 MB
WEBP_QUALITY = 30


#: the colour (RGB) of each behaviour mode's planned path over an ID frame: mode i, ``MODE_COLOURS[i % 4]``
MODE_COLOURS = ((255, 140, 0), (0, 190, 255), (255, 45, 150), (130, 220, 40))


def mode_colour(mode: int) -> tuple[int, int, int]:
    """The RGB colour behaviour mode ``mode``'s path is drawn in."""
    return MODE_COLOURS[int(mode) % len(MODE_COLOURS)]


class IdFramesError(ValueError):
    """ID frames that are missing, malformed or of another dataset; the message names the file."""


def encode_frames(images: Any, quality: int = WEBP_QUALITY) -> tuple[np.ndarray, np.ndarray]:
    """(N, H, W, 3) uint8 RGB images (any sequence of them) → (data, offsets) as the file holds them."""
    import cv2

    parts, offsets = [], [0]
    for img in images:
        ok, buf = cv2.imencode(".webp", np.ascontiguousarray(np.asarray(img)[:, :, ::-1]),
                               [cv2.IMWRITE_WEBP_QUALITY, quality])
        if not ok:
            raise IdFramesError("cannot encode an ID frame as WebP")
        parts.append(buf.ravel())
        offsets.append(offsets[-1] + len(buf))
    return np.concatenate(parts) if parts else np.zeros(0, np.uint8), np.asarray(offsets, np.int64)


def save_id_frames(path: Path, data: np.ndarray, offsets: np.ndarray, projection: np.ndarray,
                   meta: dict[str, Any]) -> Path:
    return save_npz(path, {"data": data, "offsets": offsets, "projection": projection}, meta, compress=False)


class IdFrameStore:
    """The ID frames of one checkpoint: :meth:`image` decodes a row, :meth:`project` maps world
    points onto it."""

    def __init__(self, path: str | Path, expect_rows: int | None = None) -> None:
        path, arrays, self.meta = load_npz(path, "ID frames", IdFramesError, ("data", "offsets", "projection"),
                                           default_name=ID_FRAMES_FILE, hint=" (build it with `aba bank`)")
        self.path, self.data, self.offsets = path, arrays["data"], arrays["offsets"]
        self.projection = arrays["projection"].astype(np.float64)
        if self.projection.shape != (3, 4) or self.offsets.ndim != 1 or self.offsets[-1] != len(self.data):
            raise IdFramesError(f"{path}: malformed ID frames")
        if expect_rows is not None and len(self) != expect_rows:
            raise IdFramesError(f"{path}: {len(self)} frames for {expect_rows} rows (rebuild with `aba bank`)")

    def __len__(self) -> int:
        return len(self.offsets) - 1

    def image(self, row: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of ``row``."""
        import cv2

        if not 0 <= row < len(self):
            raise IdFramesError(f"{self.path}: no row {row} (of {len(self)})")
        img = cv2.imdecode(self.data[self.offsets[row]: self.offsets[row + 1]], cv2.IMREAD_COLOR)
        if img is None:
            raise IdFramesError(f"{self.path}: row {row} does not decode")
        return np.ascontiguousarray(img[:, :, ::-1])

    def project(self, points: np.ndarray) -> np.ndarray:
        """(K, 3) world points (m) → (K, 2) pixels (u right, v down); points behind the camera → nan."""
        p = np.asarray(points, np.float64).reshape(-1, 3)
        uvw = np.c_[p, np.ones(len(p))] @ self.projection.T
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = uvw[:, :2] / uvw[:, 2:3]
        uv[uvw[:, 2] <= 0] = np.nan
        return uv
