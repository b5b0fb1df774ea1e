"""A service's process as a whole: its entry point ``python -m services.<name>`` and its
process-wide thread limits.

:func:`service_arg_parser` holds the flags every service accepts; :func:`run_service` /
:func:`service_main` parse them into a :class:`~aba_runtime.transport.TransportConfig`, set the
log format, build the service, start it and run it until SIGTERM/SIGINT
(:class:`~aba_runtime.signals.StopSignals`): usage errors exit 2, a service that cannot start
exits 1, a clean stop 0. :func:`single_threaded_numerics` limits the numeric libraries to one
thread, for a CPU-bound service that scales by processes.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Callable, Sequence

from aba_proto.keys import DEFAULT_NAMESPACE, check_chunk
from aba_runtime.service import DEFAULT_MAX_QUEUED, MAX_QUEUED_LIMIT, Service
from aba_runtime.signals import StopSignals
from aba_runtime.transport import (
    CREDENTIALS_ENV,
    DEFAULT_CONNECT_WAIT_S,
    DEFAULT_PORT,
    LOOPBACK,
    TLS_CA_ENV,
    TransportConfig,
    TransportError,
    check_tls_ca,
    env_credentials,
    env_tls_ca,
    load_credentials,
    tcp_endpoint,
)

__all__ = ["configure_logging", "run_service", "service_arg_parser", "service_main", "single_threaded_numerics"]


def service_arg_parser(name: str, description: str) -> argparse.ArgumentParser:
    """The flags every ``python -m services.<name>`` accepts."""
    p = argparse.ArgumentParser(prog=f"python -m services.{name}", description=description)
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help=f"Zenoh endpoint to attach to (repeatable; default {tcp_endpoint(LOOPBACK, DEFAULT_PORT)})")
    p.add_argument("--listen", action="append", metavar="ENDPOINT", default=[], help="Zenoh endpoint to listen on (peer mode)")
    p.add_argument("--mode", choices=("client", "peer"), default="client", help="Zenoh session mode (default client)")
    p.add_argument("--namespace", default=DEFAULT_NAMESPACE, help=f"key namespace: keys are aba/<namespace>/... (default {DEFAULT_NAMESPACE})")
    p.add_argument("--id", dest="instance_id", default=None, help="instance id (default <service>-<host>-<pid>)")
    p.add_argument("--credentials", metavar="FILE", default=None,
                   help="Zenoh user:password file for a router with access control "
                        f"(default: ${CREDENTIALS_ENV}, if set)")
    p.add_argument("--tls-ca", metavar="FILE", default=None,
                   help=f"CA certificate (PEM) to verify a tls/ router with (default: ${TLS_CA_ENV}, if set)")
    p.add_argument("--connect-wait", type=float, default=DEFAULT_CONNECT_WAIT_S, metavar="SECONDS",
                   help="while no router is reachable at start, keep trying with back-off for this long, saying so "
                        f"(0: exit at once; default {DEFAULT_CONNECT_WAIT_S:g})")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    p.add_argument("--max-seconds", type=float, default=None, help="exit after this long (for bounded runs)")
    p.add_argument("--max-queued", type=int, default=None, metavar="N",
                   help="queries accepted beyond those being served; one more is answered 'busy' "
                        f"(0 ≤ N ≤ {MAX_QUEUED_LIMIT}; default: the service's, {DEFAULT_MAX_QUEUED} unless it says)")
    return p


def configure_logging(level: str) -> None:
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S")


def run_service(factory: Callable[[argparse.Namespace, TransportConfig], Service], parser: argparse.ArgumentParser,
                argv: Sequence[str] | None = None) -> int:
    """Parse flags (usage errors exit 2), build the service, run it until signalled."""
    args = parser.parse_args(argv)
    configure_logging(args.log_level)
    try:
        check_chunk(args.namespace, "namespace")
        if args.instance_id is not None:
            check_chunk(args.instance_id, "instance id")
        credentials = load_credentials(args.credentials) if args.credentials else env_credentials()
        transport = TransportConfig(mode=args.mode, connect=tuple(args.connect or [tcp_endpoint(LOOPBACK, DEFAULT_PORT)]),
                                    listen=tuple(args.listen), credentials=credentials,
                                    connect_wait_s=args.connect_wait,
                                    tls_ca=check_tls_ca(args.tls_ca) if args.tls_ca else env_tls_ca())
    except ValueError as exc:
        parser.error(str(exc))  # exits 2
    if args.max_queued is not None and not 0 <= args.max_queued <= MAX_QUEUED_LIMIT:
        parser.error(f"--max-queued must be in [0, {MAX_QUEUED_LIMIT}]")  # exits 2
    # the stop handlers before the liveliness token exists: a SIGTERM sent as soon as the service is
    # seen alive is recorded and ends it cleanly, not by the default action (exit -15)
    signals = StopSignals()
    try:
        svc = factory(args, transport)
        if args.max_queued is not None:
            svc.set_max_queued(args.max_queued)
        svc.start()
    except (TransportError, ValueError, FileNotFoundError) as exc:
        logging.getLogger("aba").error("%s", exc)
        return 1
    svc.run_forever(args.max_seconds, signals)
    return 0


def service_main(cls: type[Service], description: str,
                 add_args: Callable[[argparse.ArgumentParser], None] | None = None,
                 build: Callable[[argparse.Namespace, TransportConfig], Service] | None = None) -> Callable[..., int]:
    """Build the ``main(argv)`` of ``python -m services.<name>`` for service class ``cls``.

    ``add_args`` adds service-specific flags; ``build`` constructs the service from the parsed
    flags (default: ``cls(transport, namespace, instance_id)``).
    """

    def main(argv: Sequence[str] | None = None) -> int:
        parser = service_arg_parser(cls.name, description)
        if add_args is not None:
            add_args(parser)
        factory = build or (lambda a, t: cls(t, a.namespace, a.instance_id))
        return run_service(factory, parser, argv)

    return main


def single_threaded_numerics() -> None:
    """One thread for BLAS/OpenMP, OpenCV and torch in this process: a CPU-bound service scales by
    processes, and idle spin-waiting pool threads slow everything down on a busy 2-core machine."""
    from threadpoolctl import threadpool_limits

    global _THREAD_LIMITS
    _THREAD_LIMITS = threadpool_limits(limits=1)  # kept alive for the life of the process
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:  # pragma: no cover - opencv is a dependency
        pass
    import sys

    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


_THREAD_LIMITS: object = None
