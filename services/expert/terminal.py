"""The terminal expert: a real person answers the robot's questions at a prompt.

For each request it prints what the robot saw and retrieved (step, reason, entropy of the
retrieved behaviour modes, the current description), writes the current camera images and the
retrieved ID frames to ``<view_dir>/<episode>-<step>.png`` for the person to look at, and reads
one answer. An answer that does not parse is refused on the spot with the grammar, and the
person is asked again; an empty answer means ``pass``.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from aba_proto import FeedbackRequest
from aba_proto.language import LanguageError, parse
from aba_runtime.images import caption


def _sheet(req: FeedbackRequest) -> np.ndarray | None:
    tiles = [caption(img, f"now: {cam}", 0.3) for cam, img in req.images.items()]
    modes = req.candidate_modes if req.candidate_modes is not None else [None] * len(req.candidate_images)
    tiles += [caption(img, f"ID #{i} mode {m}", 0.3) for i, (img, m) in enumerate(zip(req.candidate_images, modes,
                                                                                        strict=False))]
    if not tiles:
        return None
    h = max(t.shape[0] for t in tiles)
    return np.concatenate([np.pad(t, ((0, h - t.shape[0]), (0, 0), (0, 0))) for t in tiles], axis=1)


class TerminalExpert:
    name = "terminal"

    def __init__(self, view_dir: Path = Path("expert_view"), ask: Callable[[str], str] = input,
                 say: Callable[[str], None] = print, max_tries: int = 5) -> None:
        self.view_dir, self.ask, self.say, self.max_tries = Path(view_dir), ask, say, max_tries

    def answer(self, req: FeedbackRequest) -> str:
        import imageio.v2 as imageio

        sheet = _sheet(req)
        where = ""
        if sheet is not None:
            self.view_dir.mkdir(parents=True, exist_ok=True)
            path = self.view_dir / f"{req.episode_id}-{req.step}.png"
            imageio.imwrite(path, sheet)
            where = f"  (images: {path})"
        self.say(f"\n[{req.task}] step {req.step}: {req.reason}; mode entropy {req.entropy:.2f}{where}")
        if req.labels:
            self.say(f"  seen: {', '.join(req.labels)}")
        if req.description:
            self.say(f"  current description: {req.description!r}")
        if req.error:
            self.say(f"  your last answer was not accepted: {req.error.splitlines()[0]}")
        for _ in range(self.max_tries):
            text = self.ask("correspondence> ").strip() or "pass"
            try:
                parse(text)
            except LanguageError as exc:
                self.say(str(exc))
                continue
            return text
        return "pass"
