"""The seed splits, disjoint by construction, as machine-learning practice asks:

* **demonstrations** — the scripted demonstrations a policy is trained on: ``aba collect``'s
  attempt seeds ``base + 100003·c + a`` (condition number c, attempt a); collection refuses a
  seed that falls in a rollout split;
* **validation** — every choice: checkpoint selection, tuning runs, ablations, the demo's
  conditions (``aba lab eval`` by default);
* **test** — the report only (``aba lab eval --split test``), each seed once per checkpoint.

A seed's split follows from its value (:func:`split_of`), so a record's ``split`` can always be
checked against its ``seed``.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class SeedRange:
    """Seeds ``start ≤ s < stop`` of a named split."""

    name: str
    start: int
    stop: int
    purpose: str

    def __contains__(self, seed: object) -> bool:
        return isinstance(seed, int) and self.start <= seed < self.stop

    def check(self, first: int, count: int) -> None:
        """``ValueError`` unless seeds ``first … first + count − 1`` all lie in this split."""
        if first not in self or first + count - 1 not in self:
            raise ValueError(f"seeds {first}…{first + count - 1} are not all in the {self.name} split "
                             f"[{self.start}, {self.stop}) ({self.purpose})")

    def __str__(self) -> str:
        return f"{self.name} [{self.start}, {self.stop})"


VALIDATION = SeedRange("validation", 1_000, 10_000, "checkpoint selection, tuning and ablations")
TEST = SeedRange("test", 10_000, 20_000, "the report only, once per checkpoint")
ROLLOUT_SPLITS: dict[str, SeedRange] = {s.name: s for s in (VALIDATION, TEST)}
#: what a seed outside both rollout splits is called in a record
OTHER = "other"


def split_of(seed: int) -> str:
    """The rollout split of ``seed``: ``validation``, ``test`` or ``other``."""
    return next((s.name for s in ROLLOUT_SPLITS.values() if seed in s), OTHER)


def get_split(name: str) -> SeedRange:
    try:
        return ROLLOUT_SPLITS[name]
    except KeyError:
        raise ValueError(f"unknown split {name!r}; choose from {', '.join(ROLLOUT_SPLITS)}") from None


def check_demonstration_seed(seed: int) -> int:
    """A collection seed must not be a rollout seed (a demonstration would replay a test scene)."""
    if split_of(seed) != OTHER:
        raise ValueError(f"demonstration seed {seed} lies in the {split_of(seed)} split; collect with another "
                         f"--seed (rollout splits: {', '.join(str(s) for s in ROLLOUT_SPLITS.values())})")
    return seed
