"""Adapting by Analogy: shared runtime (transport, service base, launcher) and the ``aba`` CLI."""

__version__ = "0.1.0"
