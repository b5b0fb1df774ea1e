"""The method registry: every method the experiments compare, declared once.

A :class:`Method` says how the control loop acts on an OOD step (its ``retrieval``: none for
Vanilla, else the ``MatchRequest.method`` the matcher serves), whether it asks the expert, which
segmentation backend its OOD side uses, and how reports name and colour it. The CLI's choices,
the evaluation's jobs and records, the report and the matcher's dispatch all read this table.

Records keep two fields for a method, as they always have: ``method`` (its ``family``: the
control loop's behaviour, ``vanilla`` or a retrieval) and ``backend``; :func:`from_record` maps
them back to the registry name (``aba`` + ``cv`` → ``aba-cv``).
"""

from __future__ import annotations

from dataclasses import dataclass

from aba_proto.messages import MATCH_METHODS

VANILLA = "vanilla"


@dataclass(frozen=True)
class Method:
    """One compared method. ``retrieval``: ``None`` (never intervenes) or a ``MATCH_METHODS`` value."""

    name: str
    retrieval: str | None
    asks_expert: bool
    backend: str  # OOD-side segmentation: "sim" | "cv"; "" where nothing is segmented
    label: str
    colour: str
    description: str
    #: record ABA's retrieved set at each OOD step too (the baselines' retrieval analysis)
    records_aba_set: bool = False

    def __post_init__(self) -> None:
        if self.retrieval is not None and self.retrieval not in MATCH_METHODS:
            raise ValueError(f"{self.name}: retrieval {self.retrieval!r} is not one of {MATCH_METHODS}")
        if self.backend not in ("", "sim", "cv"):
            raise ValueError(f"{self.name}: backend {self.backend!r} must be '', 'sim' or 'cv'")

    @property
    def family(self) -> str:
        """The control loop's behaviour, as records store it: ``vanilla`` or the retrieval."""
        return self.retrieval or VANILLA

    @property
    def intervenes(self) -> bool:
        return self.retrieval is not None

    @property
    def needs_features(self) -> bool:
        """Retrieval by frozen image features (their ID bank is built before the matchers start)."""
        return self.retrieval == "dino-embed"

    @property
    def is_aba(self) -> bool:
        return self.retrieval == "aba"


REGISTRY: tuple[Method, ...] = (
    Method("vanilla", None, False, "", "Vanilla", "#8c8c8c", "the diffusion policy, no intervention"),
    Method("policy-embed", "policy-embed", False, "", "PolicyEmbed", "#e0a040",
           "intervention with ID observations retrieved by cosine similarity of the policy embedding E(o), no expert",
           records_aba_set=True),
    Method("dino-embed", "dino-embed", False, "", "DINOEmbed (EfficientNet-Lite0 stand-in)", "#b070c0",
           "intervention with ID observations retrieved by cosine similarity of frozen ImageNet "
           "EfficientNet-Lite0 features — a stand-in for DINOv2, whose weights cannot be downloaded here; no expert",
           records_aba_set=True),
    Method("aba", "aba", True, "sim", "ABA", "#2a7fd4",
           "Adapting by Analogy, segmentation of the OOD scene from the simulator"),
    Method("aba-cv", "aba", True, "cv", "ABA-cv", "#50b0a0",
           "Adapting by Analogy, the OOD scene segmented from RGB alone (OpenCV)"),
)
METHODS: dict[str, Method] = {m.name: m for m in REGISTRY}
NAMES: tuple[str, ...] = tuple(METHODS)
BASELINES: tuple[str, ...] = tuple(m.name for m in REGISTRY if not m.asks_expert)
ABA_METHODS: tuple[str, ...] = tuple(m.name for m in REGISTRY if m.is_aba)
#: the baselines that record ABA's set (the retrieval analysis)
SHADOW_BASELINES: tuple[str, ...] = tuple(m.name for m in REGISTRY if m.records_aba_set)


def get(name: str) -> Method:
    """The registered method ``name``; a ``ValueError`` lists the choices."""
    try:
        return METHODS[name]
    except KeyError:
        raise ValueError(f"unknown method {name!r}; choose from {', '.join(NAMES)}") from None


def from_record(family: str, backend: str = "") -> str:
    """The registry name of a record's ``method`` (family) and ``backend``."""
    for m in REGISTRY:
        if m.family == family and (not m.backend or m.backend == (backend or "sim")):
            return m.name
    return family
