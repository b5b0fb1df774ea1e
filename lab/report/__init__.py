"""``aba lab report results``: RESULTS.md, CSV tables and PNG plots, generated from the rollout records.

Input: the records of :mod:`aba_lab.eval.protocol` (``records.jsonl``; one dict per rollout: the
:class:`aba.loop.rollout.EpisodeRecord` fields plus ``key``, ``group``, ``variant``, ``worker``).
Every number in the report is computed from them; the only typed-in numbers are the paper's
real-robot results in :data:`PAPER`, shown next to the measured ones. Method names, labels,
descriptions and colours come from the method registry, :mod:`aba_domain.methods`.

Output, one CSV + PNG per figure of the paper's evaluation (into ``figures``):

* ``success.csv`` — task success per task, condition and variant (the main table);
* ``subgoals.csv`` + ``subgoals-<task>.png`` — sub-goal success per condition and variant, a panel
  per sub-goal (and one for the task), grouped bars, Wilson 95 % intervals;
* ``groups.csv`` + ``groups.png`` — task success pooled per condition group (ID, OOD background,
  OOD object) per task and variant, Wilson 95 % intervals;
* ``feedback.csv`` + ``feedback.png`` — expert feedback requests per rollout (mean ± standard
  error) of the ABA variants per condition, and as % of control steps;
* ``retrieval.csv`` (one row per baseline rollout) + ``retrieval-bins.csv`` + ``retrieval.png`` —
  precision of each baseline's retrieved set against ABA's set for the same observation
  (``|traj ∩ aba| / |aba|`` by trajectory id per OOD step, averaged over the rollout's steps that
  have ABA's set) versus rollout success.

and ``results_md`` (RESULTS.md): provenance, the tables, the figures (relative links), checks
computed from the data, and a discussion generated from the measured numbers.

The report is robust to partial evaluations: a missing variant, condition or task, or records
without the baselines' shadow lists (``retrievals[].aba``), leave blanks and notes, not errors.

Modules: :mod:`.stats` (intervals), :mod:`.records` (loading, :class:`Data`), :mod:`.tables`
(CSVs), :mod:`.plots` (PNGs), :mod:`.provenance`, :mod:`.checks` (the targets), :mod:`.discussion`,
:mod:`.paper` (the paper's numbers, the caveats), :mod:`.markdown` (RESULTS.md, :func:`write_report`).
"""

from aba_lab.report.checks import ABA_OOD_TARGET, FEEDBACK_MAX_FRACTION, Check, compute_checks
from aba_lab.report.discussion import TOLERANCE_PTS, VANILLA_EASY, discussion, functional_twins
from aba_lab.report.markdown import write_report
from aba_lab.report.paper import CAVEATS, PAPER
from aba_lab.report.plots import plot_feedback, plot_groups, plot_retrieval, plot_subgoals
from aba_lab.report.records import GROUPS, TASK_ORDER, Data, Rollout
from aba_lab.report.stats import Z95, mean_se, retrieval_precision, wilson
from aba_lab.report.tables import (
    PRECISION_BINS,
    RATE_FIELDS,
    feedback_rows,
    group_rows,
    retrieval_bin_rows,
    retrieval_rows,
    subgoal_rows,
    success_rows,
)
from aba_lab.report.text import fmt_rate

__all__ = [
    "ABA_OOD_TARGET", "CAVEATS", "FEEDBACK_MAX_FRACTION", "GROUPS", "PAPER", "PRECISION_BINS", "RATE_FIELDS",
    "TASK_ORDER", "TOLERANCE_PTS", "VANILLA_EASY", "Z95", "Check", "Data", "Rollout", "compute_checks",
    "discussion", "feedback_rows", "fmt_rate", "functional_twins", "group_rows", "mean_se", "plot_feedback",
    "plot_groups", "plot_retrieval", "plot_subgoals", "retrieval_bin_rows", "retrieval_precision", "retrieval_rows",
    "subgoal_rows", "success_rows", "wilson", "write_report",
]
