"""Adapting by Analogy, the application: the ABA control loop (:mod:`.loop`), a running system
(:mod:`.system`), the demo, the operator tools (:mod:`.tools`) and the ``aba`` command (:mod:`.cli`)."""

from aba_runtime import __version__

__all__ = ["__version__"]
