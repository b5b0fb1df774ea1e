"""Visuomotor diffusion policy with a first-class observation-embedding API (for ABA).

Modules (import them directly; this package imports nothing heavy):

* ``config``: :class:`PolicyConfig` (frozen, validated, JSON round trip);
* ``model``: :class:`DiffusionPolicy` with ``encode``, ``encode_history``,
  ``act_from_embeddings`` and ``act``; ``encoder``, ``unet``, ``normalizer``, ``ema`` its parts;
* ``dataset``: zarr replay buffer → padded (obs history, action chunk) samples;
* ``checkpoint``: ``save_checkpoint`` / ``load_policy`` (validated, checksummed) and the
  resumable training state; ``train``: the training loop; ``embedding_bank``: E(o) for every
  dataset observation; ``bench``: inference latency; ``commands``: CLI functions;
  ``synthetic``: small datasets in the same layout for tests.
"""

import os as _os

# libgomp (torch's OpenMP) busy-waits between parallel regions by default. On a shared 2-core
# machine that makes a 2-thread training step many times slower whenever another process holds a
# core. Passive waiting avoids it. It only takes effect if set
# before torch is first imported, so entry points should import this package (or set the
# variable) first; an explicit user setting wins.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def cpu_count() -> int:
    """Cores this process may use."""
    try:
        return max(1, len(_os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, _os.cpu_count() or 1)
