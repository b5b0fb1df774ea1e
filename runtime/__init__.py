"""The runtime every process shares (imported as ``aba_runtime``): Zenoh sessions and typed
transport settings, the service base class, the callers' clients and the matcher pool, retries,
the launcher that starts the services as processes, and small helpers (images, cache, latency)."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("adapting-by-analogy")  # pyproject.toml's, the one place it is written
except PackageNotFoundError:  # run from a checkout that was never installed
    __version__ = "0.0.0+unknown"
