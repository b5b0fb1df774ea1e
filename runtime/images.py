"""Images for people to look at: captions drawn with OpenCV, enlargement, GIFs written by imageio.

Frames are (H, W, 3) uint8 RGB.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np


def caption(img: np.ndarray, text: str, scale: float = 0.4, colour: tuple[int, int, int] = (255, 255, 255),
            background: tuple[int, int, int] = (0, 0, 0)) -> np.ndarray:
    """A copy of (H, W, 3) uint8 ``img`` with ``text`` on a band across its top."""
    import cv2

    out = np.ascontiguousarray(img.copy())
    h = max(12, int(26 * scale))
    cv2.rectangle(out, (0, 0), (out.shape[1], h + 4), background, -1)
    cv2.putText(out, text, (3, h), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)
    return out


def upscale(img: np.ndarray, factor: int) -> np.ndarray:
    """Nearest-neighbour enlargement of an (H, W, 3) image by an integer factor."""
    return img if factor <= 1 else np.repeat(np.repeat(img, factor, axis=0), factor, axis=1)


def write_gif(frames: Sequence[np.ndarray], path: Path, fps: float = 10.0, hold_last: int = 5) -> Path:
    """Write equally sized (H, W, 3) uint8 frames as a looping GIF; the last frame is held a little."""
    import imageio.v2 as imageio

    if not frames:
        raise ValueError("no frames to write")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(path, [*frames, *[frames[-1]] * hold_last], duration=1.0 / fps, loop=0)
    return path
