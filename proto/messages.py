"""Wire messages: one frozen dataclass per message, validated on construction and on decode.

Shapes use: H, W image height/width (pixels); T action-chunk length (control steps, 10 Hz);
D embedding width; K number of retrieval candidates. Action/proprio layouts: :mod:`aba_proto.spaces`.
Every class has a ``TYPE`` (its name on the wire) and a schema ``VERSION``; a decoder refuses
other versions. Which key carries which message: :mod:`aba_proto.keys` and ``proto/KEYS.md``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from .codec import Message, array, register
from .spaces import ACTION_DIM, PROPRIO_DIM

_IMAGE = ("uint8",)
MATCH_METHODS = ("aba", "policy-embed", "dino-embed")
#: one plain key chunk (what aba_proto.keys.check_chunk accepts): ids that become part of a key
_KEY_CHUNK = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_\-]{0,62}$")


def _require(cond: bool, what: str) -> None:
    if not cond:
        raise ValueError(what)


def _check_images(images: dict[str, np.ndarray], seg: dict[str, np.ndarray] | None) -> None:
    _require(len(images) > 0, "images: at least one camera is required")
    for cam, img in images.items():
        _require(img.ndim == 3 and img.shape[2] == 3, f"images[{cam!r}]: expected (H, W, 3), got {img.shape}")
    if seg is not None:
        for cam, s in seg.items():
            _require(cam in images, f"segmentation[{cam!r}]: no image for this camera")
            _require(s.shape == images[cam].shape[:2], f"segmentation[{cam!r}]: shape {s.shape} != image {images[cam].shape[:2]}")


@register
@dataclass(frozen=True, eq=False)
class Observation(Message):
    """One control step's sensing. images[cam]: (H, W, 3) uint8 RGB; segmentation[cam]: (H, W)
    uint8 semantic label ids; proprio: (10,) float32, see spaces. ``label_names``: the sim's label
    table (id i → ``label_names[i]``, the catalogue it was started with, a user's objects too), on
    the episode's first observation (the reply to its reset) only."""

    TYPE: ClassVar[str] = "Observation"
    VERSION: ClassVar[int] = 1
    episode_id: str
    step: int
    sim_time: float
    proprio: np.ndarray = array("float32", (PROPRIO_DIM,))
    images: dict[str, np.ndarray] = array(_IMAGE, (None, None, 3))
    segmentation: dict[str, np.ndarray] | None = array(_IMAGE, (None, None), default=None)
    task: str = ""
    condition: str = ""
    done: bool = False
    label_names: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        _require(self.step >= 0, "step must be >= 0")
        _check_images(self.images, self.segmentation)


@register
@dataclass(frozen=True, eq=False)
class ActionChunk(Message):
    """A plan of T absolute TCP targets (T, 10) float32 starting at control step ``start_step``;
    the sim executes the first ``n_execute`` of them."""

    TYPE: ClassVar[str] = "ActionChunk"
    VERSION: ClassVar[int] = 1
    episode_id: str
    start_step: int
    actions: np.ndarray = array("float32", (None, ACTION_DIM))
    n_execute: int = 8
    source: str = ""

    def __post_init__(self) -> None:
        _require(self.start_step >= 0, "start_step must be >= 0")
        _require(self.actions.shape[0] >= 1, "actions: at least one step")
        _require(1 <= self.n_execute <= self.actions.shape[0], f"n_execute {self.n_execute} not in [1, {self.actions.shape[0]}]")


@register
@dataclass(frozen=True, eq=False)
class Embedding(Message):
    """z = E(o) of one observation, (D,) float32."""

    TYPE: ClassVar[str] = "Embedding"
    VERSION: ClassVar[int] = 1
    episode_id: str
    step: int
    z: np.ndarray = array("float32", (None,))
    source: str = "policy"
    task: str = ""


@register
@dataclass(frozen=True, eq=False)
class OODVerdict(Message):
    """Detector output: nearest-neighbour cosine similarity ``score`` against the ID bank and the
    calibrated threshold; ``is_ood`` is ``score < threshold``."""

    TYPE: ClassVar[str] = "OODVerdict"
    VERSION: ClassVar[int] = 1
    episode_id: str
    step: int
    score: float
    threshold: float
    is_ood: bool
    nearest_traj: int = -1
    nearest_step: int = -1


@register
@dataclass(frozen=True, eq=False)
class MatchRequest(Message):
    """One OOD step to match: the current observation and the expert's description l.

    ``method``: ``aba`` (functional alignment from ``description``, segmented by ``backend``
    ``sim`` | ``cv``), ``policy-embed`` (cosine similarity of the policy embedding ``z`` (D,)) or
    ``dino-embed`` (cosine similarity of frozen foundation-model features of ``images``). All
    retrieve within the proprioceptive filter O_q of ``proprio``."""

    TYPE: ClassVar[str] = "MatchRequest"
    VERSION: ClassVar[int] = 2
    request_id: str
    episode_id: str
    step: int
    task: str
    description: str
    proprio: np.ndarray = array("float32", (PROPRIO_DIM,))
    images: dict[str, np.ndarray] = array(_IMAGE, (None, None, 3))
    segmentation: dict[str, np.ndarray] | None = array(_IMAGE, (None, None), default=None)
    top_m: int = 5
    backend: str = "sim"
    method: str = "aba"
    z: np.ndarray | None = array("float32", (None,), default=None)

    def __post_init__(self) -> None:
        _require(self.top_m >= 1, "top_m must be >= 1")
        _require(self.method in MATCH_METHODS, f"method must be one of {', '.join(MATCH_METHODS)}")
        _require(self.backend in ("sim", "cv"), "backend must be sim or cv")
        _require(self.method != "policy-embed" or self.z is not None, "policy-embed needs z")
        _check_images(self.images, self.segmentation)


@register
@dataclass(frozen=True, eq=False)
class MatchReply(Message):
    """Ranked candidates (best first), K of them: trajectory id, step index within it, score (f
    for ``aba``, cosine similarity for the baselines), behaviour-mode label, proprioceptive
    distance (m); ``entropy`` (nats) of the mode labels of the top-M; ``z_hat`` (To, D) the mean
    embedding history of the top-M (what the policy is fed); ``labels`` the semantic labels
    segmented in the query (``aba``); ``relaxed``: nothing was within λ_q, so every trajectory's
    nearest row was kept."""

    TYPE: ClassVar[str] = "MatchReply"
    VERSION: ClassVar[int] = 2
    request_id: str
    worker_id: str
    traj_ids: np.ndarray = array("int32", (None,))
    steps: np.ndarray = array("int32", (None,))
    scores: np.ndarray = array("float32", (None,))
    mode_labels: np.ndarray = array("int32", (None,))
    proprio_dist: np.ndarray = array("float32", (None,))
    top_m: int = 0
    entropy: float = 0.0
    z_hat: np.ndarray | None = array("float32", (None, None), default=None)
    labels: list[str] = field(default_factory=list)
    relaxed: bool = False
    method: str = "aba"
    timings_ms: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        k = self.traj_ids.shape[0]
        if not (self.steps.shape[0] == self.scores.shape[0] == self.mode_labels.shape[0]
                == self.proprio_dist.shape[0] == k):  # the messages are formatted only on failure
            for name in ("steps", "scores", "mode_labels", "proprio_dist"):
                _require(getattr(self, name).shape[0] == k, f"{name}: length != traj_ids length {k}")
        if not 0 <= self.top_m <= k:
            raise ValueError(f"top_m {self.top_m} not in [0, {k}]")


@register
@dataclass(frozen=True, eq=False)
class FeedbackRequest(Message):
    """The robot asks the expert for (refined) correspondence text. ``candidate_images`` are the
    retrieved ID frames, best first; ``candidate_modes`` their behaviour-mode labels and
    ``candidate_ids`` (M, 2) which rows they show (trajectory id, step: a console with the
    checkpoint outlines their objects from its mask index); ``labels``
    the object labels in view (in simulation the simulator's segmentation, what a person watching
    sees; otherwise those the matcher segmented); ``error`` why the previous answer
    was not accepted (empty when it was). ``segmentation[cam]``: (H, W) uint8 label ids of the
    current images (in simulation), named by ``label_names`` (id i → ``label_names[i]``): the
    evidence of the gateway's proposals and what a console draws."""

    TYPE: ClassVar[str] = "FeedbackRequest"
    VERSION: ClassVar[int] = 1
    request_id: str
    episode_id: str
    step: int
    task: str
    reason: str
    description: str = ""
    entropy: float = 0.0
    images: dict[str, np.ndarray] = array(_IMAGE, (None, None, 3), default_factory=dict)
    candidate_images: list[np.ndarray] = array(_IMAGE, (None, None, 3), default_factory=list)
    candidate_modes: np.ndarray | None = array("int32", (None,), default=None)
    candidate_ids: np.ndarray | None = array("int32", (None, 2), default=None)
    error: str = ""
    labels: list[str] = field(default_factory=list)
    segmentation: dict[str, np.ndarray] | None = array(_IMAGE, (None, None), default=None)
    label_names: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.segmentation is not None:
            _check_images(self.images, self.segmentation)


@register
@dataclass(frozen=True, eq=False)
class FeedbackReply(Message):
    """The expert's answer: templated correspondence text (see ``aba expert --templates``).
    ``expert`` says who answered: the backend's name (``oracle``, ``terminal``, ...) or
    ``memory`` when the gateway answered from its correspondence memory without asking anyone;
    ``proposal`` is the description the gateway proposed to the expert ("" when none); ``note``
    says why the answer is what it is, where that is worth recording (e.g. the oracle has no
    correspondence for an object in view, so it passed)."""

    TYPE: ClassVar[str] = "FeedbackReply"
    VERSION: ClassVar[int] = 1
    request_id: str
    text: str
    expert: str = ""
    timed_out: bool = False
    latency_s: float = 0.0
    proposal: str = ""
    note: str = ""


@register
@dataclass(frozen=True, eq=False)
class ResetRequest(Message):
    """Start a new episode of ``task`` under ``condition`` from ``seed``."""

    TYPE: ClassVar[str] = "ResetRequest"
    VERSION: ClassVar[int] = 1
    episode_id: str
    task: str
    condition: str
    seed: int


@register
@dataclass(frozen=True, eq=False)
class EpisodeSummary(Message):
    """End of an episode: sub-goal results (e.g. {"A": True, "B": False}) and overall success."""

    TYPE: ClassVar[str] = "EpisodeSummary"
    VERSION: ClassVar[int] = 1
    episode_id: str
    task: str
    condition: str
    seed: int
    steps: int
    subgoals: dict[str, bool]
    success: bool
    reason: str = ""


@register
@dataclass(frozen=True, eq=False)
class ServiceStatus(Message):
    """A service instance's health: answered on its status key."""

    TYPE: ClassVar[str] = "ServiceStatus"
    VERSION: ClassVar[int] = 1
    service: str
    instance_id: str
    state: str
    pid: int
    uptime_s: float
    version: str = ""
    keys: list[str] = field(default_factory=list)
    stats: dict[str, float] = field(default_factory=dict)
    rejected: dict[str, int] = field(default_factory=dict)


@register
@dataclass(frozen=True, eq=False)
class ErrorReply(Message):
    """A query was refused: ``code`` is a short machine-readable word, ``reason`` says why."""

    TYPE: ClassVar[str] = "ErrorReply"
    VERSION: ClassVar[int] = 1
    code: str
    reason: str
    field_path: str = ""
    request_id: str = ""


# ---------------------------------------------------------------------------- policy service
# B: batch of requests served in one forward pass; To: observation history length (oldest first).


def _check_leading(images: dict[str, np.ndarray], proprio: np.ndarray, what: str) -> None:
    """Every camera's stack and the proprio stack agree on their leading (batch / history) size."""
    _require(len(images) > 0, "images: at least one camera is required")
    for cam, img in images.items():
        _require(img.shape[0] == proprio.shape[0], f"images[{cam!r}]: {what} {img.shape[0]} != proprio {what} {proprio.shape[0]}")


@register
@dataclass(frozen=True, eq=False)
class EncodeRequest(Message):
    """Embed B observations: images[cam] (B, H, W, 3) uint8, proprio (B, 10) float32."""

    TYPE: ClassVar[str] = "EncodeRequest"
    VERSION: ClassVar[int] = 1
    request_id: str
    task: str
    images: dict[str, np.ndarray] = array(_IMAGE, (None, None, None, 3))
    proprio: np.ndarray = array("float32", (None, PROPRIO_DIM))

    def __post_init__(self) -> None:
        _check_leading(self.images, self.proprio, "batch")


@register
@dataclass(frozen=True, eq=False)
class EncodeReply(Message):
    """z = E(o) for each requested observation, (B, D) float32."""

    TYPE: ClassVar[str] = "EncodeReply"
    VERSION: ClassVar[int] = 1
    request_id: str
    z: np.ndarray = array("float32", (None, None))


@register
@dataclass(frozen=True, eq=False)
class ActRequest(Message):
    """Plan from one observation history: images[cam] (To, H, W, 3) uint8, proprio (To, 10)."""

    TYPE: ClassVar[str] = "ActRequest"
    VERSION: ClassVar[int] = 1
    request_id: str
    task: str
    images: dict[str, np.ndarray] = array(_IMAGE, (None, None, None, 3))
    proprio: np.ndarray = array("float32", (None, PROPRIO_DIM))
    seed: int = 0

    def __post_init__(self) -> None:
        _check_leading(self.images, self.proprio, "history")


@register
@dataclass(frozen=True, eq=False)
class ActFromEmbeddingsRequest(Message):
    """Plan from B embedding histories z (B, To, D) in one batched forward pass (the intervention
    path and behaviour-mode clustering). ``shared_noise``: every row starts from the same initial
    noise, so plans differ only through their embeddings."""

    TYPE: ClassVar[str] = "ActFromEmbeddingsRequest"
    VERSION: ClassVar[int] = 1
    request_id: str
    task: str
    z: np.ndarray = array("float32", (None, None, None))
    seed: int = 0
    shared_noise: bool = False


@register
@dataclass(frozen=True, eq=False)
class ActReply(Message):
    """Action plans (B, T, 10) float32 (absolute targets, spaces layout); execute rows
    ``[execute_start, execute_start + execute_len)``. ``z``: the embeddings used, (B, To, D)."""

    TYPE: ClassVar[str] = "ActReply"
    VERSION: ClassVar[int] = 1
    request_id: str
    actions: np.ndarray = array("float32", (None, None, ACTION_DIM))
    z: np.ndarray = array("float32", (None, None, None))
    execute_start: int = 0
    execute_len: int = 8
    latency_ms: float = 0.0
