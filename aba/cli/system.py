"""``aba up`` (every service as a process, supervised) and ``aba hub`` (the embedded router alone)."""

from __future__ import annotations

import zlib
from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from aba.cli.options import with_settings
from aba_runtime.launcher import Launcher, LaunchError
from aba_runtime.signals import StopSignals
from aba_runtime.supervision import RestartPolicy, default_specs
from aba_runtime.transport import DEFAULT_PORT, TransportError

console = Console(highlight=False)
_COLOURS = ("cyan", "magenta", "green", "yellow", "blue", "bright_red", "bright_cyan", "bright_magenta")


def _log_sink(name: str, line: str) -> None:
    colour = _COLOURS[zlib.crc32(name.encode()) % len(_COLOURS)]
    console.print(f"[{colour}]{name:>10}[/] | ", end="")
    console.print(line, markup=False)


def _status_table(launcher: Launcher) -> Table:
    table = Table(title=f"live services on {launcher.endpoint} (namespace {launcher.namespace})")
    for col in ("service", "instance", "pid", "state", "uptime s", "keys", "restarts"):
        table.add_column(col)
    restarts = launcher.restart_counts()
    for st in launcher.statuses():
        table.add_row(st.service, st.instance_id, str(st.pid), st.state, f"{st.uptime_s:.1f}", str(len(st.keys)),
                      str(restarts.get(st.instance_id, 0)))
    return table


def _supervision_event(message: str) -> None:
    console.print(f"[bold yellow]{'launcher':>10}[/] | ", end="")
    console.print(message, markup=False, soft_wrap=True)  # one line per event, whatever the width


def _web_console(expert_http: str) -> tuple[dict[str, str], dict[str, list[str]], str]:
    """For ``--expert web``: the gateway's own environment (its console token, kept over restarts,
    never on a command line nor in another service's environment), its extra arguments, and the
    console's URL to print."""
    import secrets

    from services.expert.web.app import TOKEN_ENV, parse_http

    try:
        host, http_port = parse_http(expert_http)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--expert-http") from None
    token = secrets.token_urlsafe(24)
    shown = f"[{host}]" if ":" in host else host
    url = (f"http://{shown}:{http_port}/?token={token}" if http_port else
           "see the expert's log line 'expert console: …' (--expert-http port 0)")
    return {TOKEN_ENV: token}, {"expert": ["--expert", "web", "--http", expert_http]}, url


def _user_args(catalog: list[Path], expert_file: list[Path], expert_timeout: float) -> dict[str, list[str]]:
    """Each service's arguments for a user's catalogue (the sim and the matcher), correspondence
    files (the gateway's oracle) and the gateway's timeout; a file that cannot be read or does not
    validate is refused before anything starts."""
    from aba.system import InputError, check_user_files

    try:
        check_user_files(catalog, expert_file)
    except InputError as exc:
        raise typer.BadParameter(str(exc), param_hint="--catalog/--expert-file") from None
    cat = [a for f in catalog for a in ("--catalog", str(f))]
    return {"sim": cat, "matcher": cat,
            "expert": [*[a for f in expert_file for a in ("--expert-file", str(f))], "--timeout", f"{expert_timeout:g}"]}


@with_settings(RestartPolicy, param="restart")
def up(
    check: bool = typer.Option(False, "--check", help="bring everything up, print the live services, shut down, exit 0"),
    port: int = typer.Option(DEFAULT_PORT, min=1, max=65535, help="loopback TCP port of the embedded hub"),
    namespace: str = typer.Option("sim0", help="key namespace (aba/<namespace>/...)"),
    matchers: int = typer.Option(1, min=1, max=64, help="number of matcher worker processes"),
    router: str | None = typer.Option(None, help="attach to an external zenohd (e.g. tcp/127.0.0.1:7447) instead of the embedded hub"),
    timeout: float = typer.Option(60.0, min=1.0, help="seconds to wait for every service to announce liveliness"),
    quiet: bool = typer.Option(False, "--quiet", help="do not stream the services' logs"),
    expert: str = typer.Option("oracle", help="oracle: the simulated expert; web: answer in the browser console "
                               "(its URL is printed); none: answer yourself with `aba expert`"),
    expert_http: str = typer.Option("127.0.0.1:8765", "--expert-http", metavar="HOST:PORT",
                                    help="with --expert web: where the console listens (loopback by default)"),
    catalog: list[Path] | None = typer.Option(None, "--catalog", help="your catalogue file (TOML/YAML) or folder of "
                                              "them: your objects and conditions, for the sim and the matcher"),
    expert_file: list[Path] | None = typer.Option(None, "--expert-file", help="the oracle's correspondences for your "
                                                  "objects (TOML/YAML file or folder), repeatable"),
    expert_timeout: float = typer.Option(30.0, "--expert-timeout", min=0.1,
                                         help="seconds the gateway waits for an answer before its fallback"),
    credentials: Path | None = typer.Option(None, help="with --router under access control: a folder of user:password "
                                            "files, one per role (robot, brain, expert); each service gets its role's"),
    tls_ca: Path | None = typer.Option(None, "--tls-ca", help="with a tls/ --router: the CA certificate (PEM) every "
                                       "process verifies the router with"),
    restart: RestartPolicy = RestartPolicy(),
    low_latency: bool = typer.Option(False, "--low-latency",
                                     help="keep the CPUs out of deep idle while up (/dev/cpu_dma_latency at 0; needs "
                                          "root): faster hand-offs between the services, idle CPUs spin (see "
                                          "runtime/latency.py)"),
) -> None:
    """Launch every service as its own process on loopback, stream their logs and restart one that
    exits (--restart); Ctrl-C stops all."""
    from aba_runtime.latency import CpuLatencyHold, LatencyError

    if expert not in ("oracle", "web", "none"):
        raise typer.BadParameter("choose oracle, web or none", param_hint="--expert")
    signals = StopSignals()  # Ctrl-C / SIGTERM: a flag only (see aba_runtime.signals.StopSignals)
    env, extra, console_url = _web_console(expert_http) if expert == "web" else ({}, {}, "")
    for service, args in _user_args(catalog or [], expert_file or [], expert_timeout).items():
        extra[service] = [*extra.get(service, []), *args]
    specs = [s for s in default_specs(matchers, extra) if not (expert == "none" and s.service == "expert")]
    if credentials is not None and router is None:
        raise typer.BadParameter("--credentials is for an external router: add --router", param_hint="--credentials")
    launcher = Launcher(namespace=namespace, port=port, specs=specs, router=router, credentials=credentials,
                        tls_ca=str(tls_ca) if tls_ca is not None else None,
                        sink=None if quiet else _log_sink, restart=restart, on_event=_supervision_event,
                        service_env={"expert": env})
    hold = CpuLatencyHold()
    try:
        if low_latency:
            try:
                hold.open()
            except LatencyError as exc:
                console.print(f"[red]error:[/] --low-latency: {exc}")
                raise typer.Exit(1) from None
            console.print(f"[bold]low latency[/] CPUs held out of deep idle ({hold.device} = 0 µs) while up")
        with launcher:
            console.print(f"[bold]hub[/] {launcher.endpoint} — starting {len(launcher.specs)} processes")
            launcher.wait_ready(timeout)
            console.print(_status_table(launcher))
            if console_url:
                console.print("[bold]expert console[/] ", end="")
                console.print(console_url, markup=False, soft_wrap=True)
            if check:
                return
            console.print(f"[bold]all services up[/] (--restart {restart.mode}); Ctrl-C to stop")
            while not signals.received:
                failure = launcher.wait_failure(0.5)  # a service that exited and will not be restarted
                if failure is not None:
                    console.print("[red]error:[/] ", end="")
                    console.print(f"{failure}\nstopping", markup=False, soft_wrap=True)
                    raise typer.Exit(1)
    except (LaunchError, TransportError) as exc:
        console.print(f"[red]error:[/] {exc}")
        raise typer.Exit(1) from None
    finally:
        hold.close()
        counts = {k: v for k, v in launcher.restart_counts().items() if v}
        if counts:
            console.print("restarts: " + ", ".join(f"{k} ×{v}" for k, v in sorted(counts.items())))
        console.print("[bold]stopped[/] all services")


def hub(
    port: int = typer.Option(DEFAULT_PORT, min=1, max=65535, help="TCP port to listen on"),
    host: str = typer.Option("127.0.0.1", help="address to listen on (loopback unless you mean to serve a network)"),
) -> None:
    """Run the embedded Zenoh hub alone, as a router that outlives the systems attached to it
    (`aba up --router tcp/HOST:PORT`, services started by hand, tools); Ctrl-C stops it. Clients
    reconnect by themselves when it is restarted on the same port."""
    import time

    from aba_runtime.transport import hub_config, open_session, tcp_endpoint

    signals = StopSignals()
    try:
        session = open_session(hub_config(port, host))
    except (TransportError, ValueError) as exc:
        console.print(f"[red]error:[/] {exc}")
        raise typer.Exit(1) from None
    console.print(f"[bold]hub[/] listening on {tcp_endpoint(host, port)}; Ctrl-C to stop")
    try:
        while not signals.received:
            time.sleep(0.2)
    finally:
        session.close()
    console.print("[bold]stopped[/] the hub")
