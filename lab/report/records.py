"""Loading the records: one :class:`Rollout` per record, indexed by :class:`Data` for the tables.

A record is a dict as :mod:`aba_lab.eval.protocol` writes it (the :class:`aba.loop.rollout.EpisodeRecord`
fields plus ``key``, ``group``, ``variant``, ``worker``). Missing fields get neutral defaults, so
records of older or partial evaluations still load.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from aba_domain.methods import NAMES, SHADOW_BASELINES, from_record
from aba_lab.report.stats import retrieval_precision

GROUPS = ("ID", "OOD background", "OOD object")
TASK_ORDER = ("sweep-trash", "object-in-cup")


@dataclass
class Rollout:
    """One rollout: ``variant`` is the method's registry name, ``precision`` the retrieval precision
    against ABA's set (``None`` where no step had ABA's set), ``raw`` the record itself."""

    task: str
    condition: str
    group: str
    variant: str
    seed: int
    success: bool
    subgoals: dict[str, bool]
    steps: int
    feedback: int
    precision: float | None
    precision_steps: int
    raw: dict[str, Any] = field(repr=False)


def _catalog_info() -> tuple[dict[str, list[str]], Any]:
    """Each task's conditions in catalogue order (for ordering), and the catalogue (for missing groups)."""
    try:
        from aba_domain.catalog import TASKS, load_catalog

        cat = load_catalog([])
        return {t: [c.name for c in cat.conditions_for(t)] for t in TASKS}, cat
    except Exception:  # the report never depends on the simulator package being importable
        return {}, None


def _group_of(rec: dict[str, Any], cat: Any) -> str:
    if rec.get("group"):
        return str(rec["group"])
    if cat is not None:
        try:
            from aba_lab.eval.protocol import condition_group

            return condition_group(cat, rec["task"], rec["condition"])
        except Exception:
            pass
    return "unknown"


def _variant(rec: dict[str, Any]) -> str:
    """The registry name of the record's method (records before ``variant`` existed: method + backend)."""
    if rec.get("variant"):
        return str(rec["variant"])
    return from_record(str(rec.get("method", "?")), str(rec.get("backend") or ""))


def _normalise(records: Sequence[dict[str, Any]], cat: Any) -> list[Rollout]:
    out = []
    for rec in records:
        prec, nprec = retrieval_precision(rec.get("retrievals") or [])
        out.append(Rollout(
            task=str(rec.get("task", "?")), condition=str(rec.get("condition", "?")), group=_group_of(rec, cat),
            variant=_variant(rec), seed=int(rec.get("seed", 0)), success=bool(rec.get("success", False)),
            subgoals={str(k): bool(v) for k, v in (rec.get("subgoals") or {}).items()},
            steps=int(rec.get("steps", 0) or 0), feedback=int(rec.get("feedback_requests", 0) or 0),
            precision=prec, precision_steps=nprec, raw=rec))
    return out


class Data:
    """The rollouts indexed for the tables: orders of tasks, conditions, variants, sub-goals.

    Tasks follow :data:`TASK_ORDER`, variants the method registry, conditions their group
    (:data:`GROUPS`) then catalogue order; names the tables do not know come after, sorted.
    ``cells`` holds the rollouts per (task, condition, variant), ``group_cells`` per (task, group, variant).
    """

    def __init__(self, records: Sequence[dict[str, Any]]):
        catalog_order, cat = _catalog_info()
        self.rolls = _normalise(records, cat)
        tasks_seen = list(dict.fromkeys(r.task for r in self.rolls))
        self.tasks = [t for t in TASK_ORDER if t in tasks_seen] + [t for t in tasks_seen if t not in TASK_ORDER]
        seen_v = set(r.variant for r in self.rolls)
        self.variants = [v for v in NAMES if v in seen_v] + sorted(seen_v - set(NAMES))
        self.groups = [g for g in GROUPS if any(r.group == g for r in self.rolls)] + sorted(
            {r.group for r in self.rolls} - set(GROUPS))
        self.conditions: dict[str, list[str]] = {}
        self.group_of: dict[tuple[str, str], str] = {}
        self.subgoals: dict[str, list[str]] = {}
        self.subgoal_names: dict[str, dict[str, str]] = {}
        for t in self.tasks:
            self._index_task(t, catalog_order.get(t, []))
        self.cells: dict[tuple, list[Rollout]] = defaultdict(list)  # (task, condition, variant)
        self.group_cells: dict[tuple, list[Rollout]] = defaultdict(list)  # (task, group, variant)
        for r in self.rolls:
            self.cells[(r.task, r.condition, r.variant)].append(r)
            self.group_cells[(r.task, r.group, r.variant)].append(r)

    def _index_task(self, t: str, order: list[str]) -> None:
        """The task's conditions (ordered), their groups, its sub-goals and their names."""
        rs = [r for r in self.rolls if r.task == t]
        for r in rs:
            self.group_of.setdefault((t, r.condition), r.group)
        appearance = list(dict.fromkeys(r.condition for r in rs))

        def key(c: str) -> tuple:
            g = self.group_of[(t, c)]
            return (self.groups.index(g), order.index(c) if c in order else len(order), appearance.index(c))

        self.conditions[t] = sorted(appearance, key=key)
        self.subgoals[t] = sorted({k for r in rs for k in r.subgoals})
        names: dict[str, str] = {}
        for r in rs:
            for k, v in (r.raw.get("subgoal_names") or {}).items():
                names.setdefault(str(k), str(v))
        self.subgoal_names[t] = names

    def rate(self, rolls: Sequence[Rollout], subgoal: str | None = None) -> tuple[int, int]:
        """(successes, rollouts) of the task, or of one sub-goal."""
        if subgoal is None:
            return sum(r.success for r in rolls), len(rolls)
        return sum(r.subgoals.get(subgoal, False) for r in rolls), len(rolls)

    def group_rate(self, task: str, group: str, variant: str) -> float | None:
        k, n = self.rate(self.group_cells.get((task, group, variant), []))
        return k / n if n else None

    def sg_label(self, task: str, sg: str) -> str:
        name = self.subgoal_names[task].get(sg)
        return f"{sg} {name}" if name else sg

    @property
    def has_retrieval(self) -> bool:
        """Whether some baseline rollout has ABA's shadow set (the retrieval analysis has data)."""
        return any(r.variant in SHADOW_BASELINES and r.precision is not None for r in self.rolls)
