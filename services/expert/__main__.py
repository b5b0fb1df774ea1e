"""Entry point: `python -m services.expert --help`.

``--mode oracle|terminal|web`` is accepted as another spelling of ``--expert`` (the issue's
``--mode web``); ``--mode client|peer`` stays the Zenoh session mode every service takes."""

import sys
from collections.abc import Sequence

from aba_runtime.process import service_main

from .service import ExpertService, add_args, build

_BACKENDS = ("oracle", "terminal", "web")
_main = service_main(ExpertService, "ABA expert gateway (answers the robot's correspondence questions).", add_args=add_args, build=build)


def expert_argv(argv: Sequence[str]) -> list[str]:
    """``--mode web`` / ``--mode=web`` (any backend name) → ``--expert web``; the rest unchanged."""
    out: list[str] = []
    it = iter(argv)
    for a in it:
        if a == "--mode":
            value = next(it, None)
            if value in _BACKENDS:
                out += ["--expert", value]
                continue
            out += [a] if value is None else [a, value]
        elif a.startswith("--mode=") and a.split("=", 1)[1] in _BACKENDS:
            out += ["--expert", a.split("=", 1)[1]]
        else:
            out.append(a)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    return _main(expert_argv(sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
    raise SystemExit(main())
