"""The terminal expert: a real person answers the robot's questions at a prompt.

For each request it prints what the robot saw and retrieved (step, reason, entropy of the
retrieved behaviour modes, the current description, the objects in view and the gateway's
proposal), writes a sheet of the camera images (each at least :data:`MIN_CAMERA_PX` pixels tall)
over the retrieved ID frames to ``<view_dir>/<episode>-<step>.png`` for the person to look at, and
reads one answer. The answer is read as the web console reads it (:func:`.reading.read_answer`):
a template, or a plain sentence ("it's basically a pen"), shown back as the template it maps to
for the person to confirm. An empty answer takes the proposal (``pass`` without one); a sentence
that cannot be read gets a suggestion, and the person is asked again.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from aba_proto import FeedbackRequest
from aba_runtime.images import caption, upscale

from .proposals import Proposal
from .reading import read_answer, vocabulary

#: the camera images' height on the sheet, at least (px; the ID frames come at half of it)
MIN_CAMERA_PX = 192


def _fit(img: np.ndarray, height: int) -> np.ndarray:
    return upscale(img, max(1, -(-height // img.shape[0])))


def _row(tiles: list[np.ndarray]) -> np.ndarray:
    h = max(t.shape[0] for t in tiles)
    return np.concatenate([np.pad(t, ((0, h - t.shape[0]), (0, 0), (0, 0))) for t in tiles], axis=1)


def sheet(req: FeedbackRequest) -> np.ndarray | None:
    """The cameras (each ≥ :data:`MIN_CAMERA_PX` tall) over the retrieved ID frames, one image."""
    cams = [caption(_fit(img, MIN_CAMERA_PX), f"now: {cam}", 0.5) for cam, img in req.images.items()]
    modes = req.candidate_modes if req.candidate_modes is not None else [None] * len(req.candidate_images)
    ids = [caption(_fit(img, MIN_CAMERA_PX // 2), f"ID #{i + 1} mode {m}", 0.35)
           for i, (img, m) in enumerate(zip(req.candidate_images, modes, strict=False))]
    rows = [_row(r) for r in (cams, ids) if r]
    if not rows:
        return None
    w = max(r.shape[1] for r in rows)
    return np.concatenate([np.pad(r, ((0, 0), (0, w - r.shape[1]), (0, 0))) for r in rows], axis=0)


class TerminalExpert:
    name = "terminal"

    def __init__(self, view_dir: Path = Path("expert_view"), ask: Callable[[str], str] = input,
                 say: Callable[[str], None] = print, max_tries: int = 5) -> None:
        self.view_dir, self.ask, self.say, self.max_tries = Path(view_dir), ask, say, max_tries

    def answer(self, req: FeedbackRequest, proposal: Proposal | None = None) -> str:
        self._show(req, proposal)
        vocab = vocabulary(req)
        for _ in range(self.max_tries):
            text = self.ask("correspondence> ").strip()
            if not text:
                return proposal.text if proposal is not None else "pass"
            reading = read_answer(text, vocab)
            if reading["ok"] and not reading["mapped"]:
                return reading["text"]
            if reading["ok"]:  # a plain sentence: the template it says, to confirm
                self.say(f"  understood as: {reading['text']!r}")
                if self.ask("  send it? [Y/n] ").strip().lower() in ("", "y", "yes"):
                    return reading["text"]
                continue
            self._explain(reading)
        return "pass"

    def _show(self, req: FeedbackRequest, proposal: Proposal | None) -> None:
        import imageio.v2 as imageio

        img = sheet(req)
        where = ""
        if img is not None:
            self.view_dir.mkdir(parents=True, exist_ok=True)
            path = self.view_dir / f"{req.episode_id}-{req.step}.png"
            imageio.imwrite(path, img)
            where = f"  (images: {path})"
        self.say(f"\n[{req.task}] step {req.step}: {req.reason}; mode entropy {req.entropy:.2f}{where}")
        if req.labels:
            self.say(f"  in view: {', '.join(req.labels)}")
        if req.description:
            self.say(f"  description in force: {'; '.join(req.description.splitlines())}")
        if req.error:
            self.say(f"  your last answer was not accepted: {req.error.splitlines()[0]}")
        if proposal is not None:
            self.say(f"  proposal: {'; '.join(proposal.text.splitlines())} (Enter takes it)")
        self.say("  answer with a template or in plain words, e.g. \"it's basically a pen\"")

    def _explain(self, reading: dict[str, Any]) -> None:
        self.say(f"  {reading['error']}")
        for c in reading.get("choices", []):
            self.say(f"    {c['ood']}: {'; '.join(c['text'].splitlines())}")
        if not reading.get("choices"):
            self.say(f"  try: {reading['suggestion']}   (forms: {' | '.join(reading['forms'])})")
