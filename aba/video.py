"""Frames for people to look at: retrieved ID frames and annotated episode videos."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from aba_domain.id_frames import mode_colour
from aba_domain.mask_index import mask_colour
from aba_runtime.images import caption, upscale


class IdFrames:
    """The ID frame of a retrieved (trajectory, step), as a person sees it: the checkpoint's
    ``id-frames.npz`` (the demonstration's front image, in colour) with the row's planned
    end-effector path drawn over it in its behaviour mode's colour; else the dataset's front image
    (``<data>/<task>.zarr``); else the row's ID segmentation masks in colour (``masks-sim.npz``)."""

    def __init__(self, ckpt_dir: Path, task: str, data_dir: Path = Path("data")) -> None:
        self.ckpt_dir, self.task, self.dataset = Path(ckpt_dir), task, Path(data_dir) / f"{task}.zarr"
        self._rgb = self._index = self._first = self._store = self._plans = None
        self.kind = ""

    def _load(self) -> None:
        from aba_domain.embedding_bank import load_bank
        from aba_domain.id_frames import ID_FRAMES_FILE, IdFrameStore

        bank = load_bank(self.ckpt_dir)
        n_traj = int(bank.episode.max()) + 1
        self._first = np.searchsorted(bank.episode, np.arange(n_traj))
        if (self.ckpt_dir / ID_FRAMES_FILE).is_file():
            from aba_domain.plan_bank import load_plans

            self._store, self.kind = IdFrameStore(self.ckpt_dir, expect_rows=len(bank)), "RGB"
            self._plans = load_plans(self.ckpt_dir, expect_rows=len(bank))
        elif self.dataset.exists():
            from aba_domain.replay_buffer import ReplayBuffer

            self._rgb, self.kind = ReplayBuffer.open(self.dataset).data["img_front"], "RGB"
        else:
            from aba_domain.mask_index import load_index

            self._index, self.kind = load_index(self.ckpt_dir / "masks-sim.npz"), "masks"

    def frame(self, traj: int, step: int, mode: int | None = None) -> np.ndarray:
        """(H, W, 3) uint8; with the ID frames, the row's plan drawn in ``mode``'s colour."""
        if self._first is None:
            self._load()
        row = int(self._first[traj]) + int(step)
        if self._store is not None:
            return self._with_plan(self._store.image(row), row, mode)
        if self._rgb is not None:
            return np.asarray(self._rgb[row])
        ix = self._index
        out = np.zeros((*ix.shape, 3), dtype=np.uint8)
        for li, lb in enumerate(ix.labels):
            m = ix.masks([row], "front", lb)[0]
            out[m] = mask_colour(li)
        return out

    def _with_plan(self, img: np.ndarray, row: int, mode: int | None) -> np.ndarray:
        """``img`` with the row's planned TCP path (its Tp positions) from a dot to an arrowhead."""
        import cv2

        uv = self._store.project(np.asarray(self._plans[row, :, :3], np.float64))
        uv = uv[np.isfinite(uv).all(axis=1)]
        if len(uv) < 2:
            return img
        colour = mode_colour(mode or 0)
        pts = np.round(uv * 4).astype(np.int32)  # 2 fractional bits: a smooth line on a small image
        out = np.ascontiguousarray(img.copy())
        cv2.polylines(out, [pts[:-1]], False, colour, 1, cv2.LINE_AA, shift=2)
        cv2.arrowedLine(out, tuple(pts[-2]), tuple(pts[-1]), colour, 1, cv2.LINE_AA, shift=2, tipLength=0.6)
        cv2.circle(out, tuple(pts[0]), 4, colour, -1, cv2.LINE_AA, shift=2)
        return out


class AnnotatedVideo:
    """Frames of one episode with the loop's state drawn on: the OOD flag and score, the expert's
    description in force, and the best retrieved ID frame beside the current cameras."""

    def __init__(self, ckpt_dir: Path, task: str, condition: str, method: str, scale: int = 2) -> None:
        self.task, self.condition, self.method, self.scale = task, condition, method, scale
        self.id_frames = IdFrames(ckpt_dir, task)
        self.info = None
        self._retrieved: np.ndarray | None = None

    def update(self, info) -> None:  # info: aba.loop.rollout.ChunkInfo
        self.info = info
        m = info.match
        if m is not None and len(m.traj_ids):
            try:
                self._retrieved = self.id_frames.frame(int(m.traj_ids[0]), int(m.steps[0]), int(m.mode_labels[0]))
            except Exception:  # a missing index only costs the picture
                self._retrieved = None
        elif not info.ood:
            self._retrieved = None

    def frame(self, obs) -> np.ndarray:
        import cv2

        h = obs.images["front"].shape[0]
        right = self._retrieved if self._retrieved is not None else np.zeros((h, h, 3), np.uint8)
        row = np.concatenate([obs.images["front"], obs.images["wrist"], right], axis=1)
        img = upscale(row, self.scale)
        img = caption(img, f"{self.condition} | {self.method} | t={obs.step}")
        i = self.info
        band = np.zeros((44, img.shape[1], 3), np.uint8)
        if i is not None:
            flag, col = ("OOD", (255, 80, 80)) if i.ood else ("nominal", (120, 230, 120))
            cv2.putText(band, f"{flag} score {i.score:.3f} (lambda {i.threshold:.3f})", (4, 14),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.4, col, 1, cv2.LINE_AA)
            text = (i.description or "-").replace("\n", "; ")
            cv2.putText(band, f"expert: {text}"[:90], (4, 32), cv2.FONT_HERSHEY_SIMPLEX, 0.36,
                        (255, 230, 120) if i.asked else (220, 220, 220), 1, cv2.LINE_AA)
        if self._retrieved is not None:
            kind = self.id_frames.kind or "ID"
            cv2.putText(img, f"retrieved ID ({kind})", (2 * h * self.scale + 4, img.shape[0] - 6),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.38, (255, 255, 255), 1, cv2.LINE_AA)
        return np.concatenate([img, band], axis=0)
