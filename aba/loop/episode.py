"""What one episode is run with and what it records: the loop's settings (:class:`AbaConfig`), the
per-chunk decision (:class:`ChunkInfo`), the episode's record (:class:`EpisodeRecord`, the rows of
``aba rollout --json`` and of the evaluation's records) and their summary."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from aba_proto import MatchReply
from aba_runtime.settings import setting, validate


@dataclass(frozen=True)
class AbaConfig:
    """Settings of the control loop, validated on construction (defaults are the ones the reported
    results use). The entropy is in nats: with n_c = 2 modes its maximum is ln 2 ≈ 0.69 (a 3/2
    split of M = 5 is ≈ 0.67)."""

    top_m: int = setting(5, "retrieved ID observations averaged into ẑ", min=1, max=100)
    entropy_threshold: float = setting(0.6, "ask the expert while the mode entropy (nats) is above", min=0.0)
    max_refinements: int = setting(1, "expert refinements per OOD step, after the first description", min=0, max=10)
    max_reasks: int = setting(2, "re-asks after an answer that does not parse, per question", min=0, max=10)
    current_proprio: bool = setting(False, "ablation: ẑ with the current proprioception instead of the retrieved",
                                    flag="--splice-proprio")
    execute: int | None = setting(None, "actions executed per plan, every method (unset: the policy's Ta)",
                                  min=1, max=64)
    execute_intervened: int | None = setting(4, "actions executed per plan acted on ẑ (the interventions' OOD "
                                             "chunks) before the next detect and match", min=1, max=64)

    def __post_init__(self) -> None:
        validate(self)


@dataclass
class EpisodeRecord:
    """One rollout's outcome (the ``episodes`` rows of ``aba rollout --json``)."""

    task: str
    condition: str
    method: str
    seed: int
    subgoals: dict[str, bool]
    subgoal_names: dict[str, str]
    success: bool
    steps: int
    feedback_requests: int = 0  # questions to the expert (a person or the oracle), not those memory answered
    memory_answers: int = 0  # questions the gateway answered from its correspondence memory
    wall_s: float = 0.0
    policy_ms_p50: float = 0.0
    reason: str = ""
    chunks: int = 0
    ood_chunks: int = 0  # chunks the detector flagged OOD
    interventions: int = 0  # chunks acted on a retrieved ẑ
    expert_timeouts: int = 0
    parse_errors: int = 0  # expert answers that did not parse (each was sent back with the error)
    matcher_retries: int = 0  # requests re-sent to another matcher worker
    retries: dict[str, int] = field(default_factory=dict)  # retried queries per key (policy/act, matcher/match, …)
    recovery_s: float = 0.0  # seconds from the first failure of a retried query to its answer, summed
    sim_lost: bool = False  # the sim went away mid-episode (reason: "error: sim lost: …")
    relaxed_matches: int = 0  # matches where nothing was within λ_q
    detector_errors: int = 0  # vanilla: chunks without an OOD verdict (no bank for the checkpoint)
    match_ms_p50: float = 0.0
    descriptions: list[dict[str, Any]] = field(default_factory=list)  # {step, reason, text, timed_out, error,
    #                                                                    expert, proposal}
    retrievals: list[dict[str, Any]] = field(default_factory=list)  # per OOD chunk: {step, traj (top-M), aba (shadow)}
    ood_scores: list[float] = field(default_factory=list)  # the detector's score per chunk (threshold: ood_threshold)
    ood_threshold: float = float("nan")
    backend: str = ""
    split: str = ""  # the seed's split (aba_domain.seeds): validation, test or other

    def to_json(self) -> dict:
        return asdict(self)


@dataclass
class Summary:
    episodes: int
    success_rate: float
    subgoal_rates: dict[str, float] = field(default_factory=dict)
    mean_steps: float = 0.0
    mean_feedback_requests: float = 0.0
    feedback_per_step: float = 0.0  # Σ feedback requests / Σ control steps
    ood_chunk_rate: float = 0.0


def summarise(records: list[EpisodeRecord]) -> Summary:
    if not records:
        return Summary(0, 0.0)
    names = sorted({k for r in records for k in r.subgoals})
    steps = sum(r.steps for r in records)
    chunks = sum(r.chunks for r in records)
    return Summary(
        episodes=len(records),
        success_rate=float(np.mean([r.success for r in records])),
        subgoal_rates={k: float(np.mean([r.subgoals.get(k, False) for r in records])) for k in names},
        mean_steps=float(np.mean([r.steps for r in records])),
        mean_feedback_requests=float(np.mean([r.feedback_requests for r in records])),
        feedback_per_step=float(sum(r.feedback_requests for r in records) / max(1, steps)),
        ood_chunk_rate=float(sum(r.ood_chunks for r in records) / max(1, chunks)),
    )


@dataclass
class ChunkInfo:
    """What the loop decided for one chunk (for videos and monitors)."""

    step: int
    ood: bool
    score: float
    threshold: float
    description: str = ""
    asked: bool = False
    match: MatchReply | None = None
