"""What the console shows of a question, as JSON-ready data: images as PNG data URLs, the
segmentation as one alpha mask per label (the browser tints and highlights them), and the label
vocabularies the answer is read against (:mod:`services.expert.reading`).

The retrieved ID frames get one layer per ID label from their rows' masks in the checkpoint's
mask index or, when drawn from that index, back from their colours (``mask_colour``).
"""

from __future__ import annotations

import base64
from collections.abc import Mapping, Sequence
from typing import Any

import cv2
import numpy as np

from aba_domain.catalog import NON_MASK_LABELS
from aba_domain.id_frames import mode_colour
from aba_domain.mask_index import mask_colour
from aba_proto import FeedbackRequest

from ..reading import Vocabulary

#: why the robot asks, in words (FeedbackRequest.reason → text)
REASONS = {
    "no-description": "no description yet: the scene is OOD and the robot has no correspondence for it",
    "high-entropy": "the retrieved ID frames disagree (their behaviour modes' entropy is above the threshold): "
                    "refine the description",
    "unparseable": "the last answer was not understood",
    "shadow": "a baseline records what ABA would have retrieved (not counted as feedback)",
}


def png_data_url(img: np.ndarray) -> str:
    """(H, W, 3) RGB or (H, W, 4) RGBA uint8 → ``data:image/png;base64,…``."""
    arr = np.ascontiguousarray(img, dtype=np.uint8)
    if arr.ndim == 3 and arr.shape[2] == 3:
        arr = cv2.cvtColor(arr, cv2.COLOR_RGB2BGR)
    elif arr.ndim == 3 and arr.shape[2] == 4:
        arr = cv2.cvtColor(arr, cv2.COLOR_RGBA2BGRA)
    ok, buf = cv2.imencode(".png", arr)
    if not ok:
        raise ValueError(f"cannot encode an image of shape {img.shape} as PNG")
    return "data:image/png;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def _layer(label: str, mask: np.ndarray) -> dict[str, Any]:
    """A label's pixels as an alpha-only PNG, with its centroid and area as fractions of the image."""
    h, w = mask.shape
    ys, xs = np.nonzero(mask)
    rgba = np.zeros((h, w, 4), np.uint8)
    rgba[mask] = (255, 255, 255, 255)
    return {"label": label, "src": png_data_url(rgba), "cx": float(xs.mean() + 0.5) / w,
            "cy": float(ys.mean() + 0.5) / h, "area": float(mask.mean())}


def mask_layers(segmentation: np.ndarray, table: Mapping[int, str]) -> list[dict[str, Any]]:
    """One layer per labelled segment of a (H, W) uint8 id image (not background or table)."""
    seg = np.asarray(segmentation)
    out = []
    for i in np.unique(seg):
        label = table.get(int(i), f"#{int(i)}")
        if label not in NON_MASK_LABELS:
            out.append(_layer(label, seg == i))
    return out


def drawn_mask_layers(img: np.ndarray, labels: Sequence[str]) -> list[dict[str, Any]]:
    """The layers of an ID frame drawn from the mask index (each label ``i`` of ``labels`` in
    ``mask_colour(i)``, the rest black); [] for any other image (the dataset's RGB) and for a
    colour two labels share."""
    colours: dict[tuple[int, ...], list[str]] = {}
    for i, lb in enumerate(labels):
        colours.setdefault(tuple(int(c) for c in mask_colour(i)), []).append(lb)
    flat = np.ascontiguousarray(img, dtype=np.uint8).reshape(-1, 3)
    present = [tuple(int(c) for c in u) for u in np.unique(flat, axis=0)]
    if any(c != (0, 0, 0) and c not in colours for c in present):
        return []
    return [_layer(colours[c][0], np.all(img == np.array(c, np.uint8), axis=-1))
            for c in present if c != (0, 0, 0) and len(colours[c]) == 1]


def candidate_layers(img: np.ndarray, masks: Mapping[str, np.ndarray] | None,
                     index_labels: Sequence[str] | None) -> list[dict[str, Any]]:
    """The label layers of one retrieved ID frame: from its row's masks (``masks``: label → (H, W)
    bool, the mask index's) when they fit the image, else recovered from a frame drawn from the
    mask index (:func:`drawn_mask_layers`), else none."""
    if masks is not None and all(m.shape == img.shape[:2] for m in masks.values()):
        return [_layer(lb, m) for lb, m in masks.items() if lb not in NON_MASK_LABELS and m.any()]
    return drawn_mask_layers(img, index_labels) if index_labels else []


def question_view(req: FeedbackRequest, segmentation: Mapping[str, np.ndarray] | None,
                  table: Mapping[int, str], vocab: Vocabulary, index_labels: Sequence[str] | None = None,
                  candidate_masks: Sequence[Mapping[str, np.ndarray]] | None = None) -> dict[str, Any]:
    """The images of a question: each camera with its label layers (when the request carries its
    segmentation), and the retrieved ID frames with their behaviour modes and their layers
    (:func:`candidate_layers`; ``candidate_masks``: each frame's masks, from the mask index)."""
    cams = []
    for cam, img in req.images.items():
        seg = (segmentation or {}).get(cam)
        layers = mask_layers(seg, table) if seg is not None and seg.shape == img.shape[:2] else []
        cams.append({"camera": cam, "src": png_data_url(img), "w": int(img.shape[1]), "h": int(img.shape[0]),
                     "layers": layers})
    modes: Sequence[Any] = req.candidate_modes.tolist() if req.candidate_modes is not None else []
    cands = [{"src": png_data_url(img), "rank": i + 1, "mode": int(modes[i]) if i < len(modes) else None,
              "mode_colour": "#{:02x}{:02x}{:02x}".format(*mode_colour(modes[i])) if i < len(modes) else None,
              "w": int(img.shape[1]), "h": int(img.shape[0]),
              "layers": candidate_layers(img, candidate_masks[i] if candidate_masks and i < len(candidate_masks) else None,
                                         index_labels)}
             for i, img in enumerate(req.candidate_images)]
    colours = {lb: "#{:02x}{:02x}{:02x}".format(*(int(c) for c in mask_colour(i)))
               for i, lb in enumerate(index_labels or ())}
    return {"cameras": cams, "candidates": cands, "vocab": vocab.as_json(), "id_colours": colours,
            "why": REASONS.get(req.reason, req.reason)}
