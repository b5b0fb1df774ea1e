"""The matcher's errors: a query it cannot answer (both are ``ValueError``)."""

from __future__ import annotations


class MatcherError(ValueError):
    """A query the matcher cannot answer (bad shapes, unknown labels, ...)."""


class NoCandidatesError(MatcherError):
    """No ID trajectory has a row within λ_q of the current proprioception."""


__all__ = ["MatcherError", "NoCandidatesError"]
