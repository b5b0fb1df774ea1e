"""``aba expert``: a person answers the robot's correspondence questions, at this terminal or in
the browser console (start the system with ``aba up --expert none``)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

console = Console(highlight=False)


def expert(
    templates: bool = typer.Option(False, "--templates", help="print the correspondence grammar and exit"),
    connect: str = typer.Option("tcp/127.0.0.1:7447", help="the system's hub or router"),
    namespace: str = typer.Option("sim0", help="key namespace of the system"),
    timeout: float = typer.Option(120.0, min=1.0, help="seconds the robot waits for you before its fallback"),
    web: str | None = typer.Option(None, "--web", metavar="HOST:PORT",
                                   help="answer in the browser console served here (e.g. 127.0.0.1:8765) instead of "
                                        "at this prompt; its URL is printed"),
    checkpoints: Path = typer.Option(Path("checkpoints"), help="checkpoints whose ID side the proposals use"),
    memory: Path | None = typer.Option(None, help="remember your answers in this SQLite file [default: your "
                                       "state folder's aba/expert-memory.sqlite]"),
    no_memory: bool = typer.Option(False, "--no-memory", help="remember nothing"),
) -> None:
    """Answer the robot's correspondence questions yourself (start the system with `aba up --expert none`)."""
    from aba_proto.language import TEMPLATES_HELP

    if templates:
        typer.echo(TEMPLATES_HELP)
        return
    from aba_runtime.signals import StopSignals
    from aba_runtime.transport import TransportError, client_config
    from services.expert.memory import MemoryFileError
    from services.expert.service import ExpertService, make_gateway

    try:
        gateway, server = make_gateway("web" if web is not None else "terminal", timeout_s=timeout, memory=memory,
                                       no_memory=no_memory, checkpoints=checkpoints, http=web)
    except (ValueError, MemoryFileError) as exc:  # a bad address, a memory file that cannot be used
        console.print(f"[red]error:[/] {exc}")
        raise typer.Exit(2) from None
    svc = ExpertService(client_config(connect), namespace, "expert-human", gateway=gateway, web=server)
    signals = StopSignals()  # before the service is seen alive (see aba_runtime.process.run_service)
    try:
        svc.start()
    except (TransportError, ValueError) as exc:
        console.print(f"[red]error:[/] {exc}")
        raise typer.Exit(1) from None
    console.print(f"answering as expert-human on {connect}" + (" in the browser" if web else "") + "; Ctrl-C to stop")
    svc.run_forever(signals=signals)
