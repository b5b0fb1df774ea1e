"""The ``aba`` command line. Each subcommand has ``--help``; usage errors exit with code 2."""

from __future__ import annotations

import zlib
from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from aba.runtime.launcher import Launcher, LaunchError, RestartPolicy, default_specs
from aba.runtime.service import StopSignals
from aba.runtime.transport import DEFAULT_PORT, TransportError

from .options import with_settings

app = typer.Typer(
    name="aba",
    help="Adapting by Analogy: OOD generalisation of a visuomotor diffusion policy through expert functional correspondences.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
console = Console(highlight=False)
_COLOURS = ("cyan", "magenta", "green", "yellow", "blue", "bright_red", "bright_cyan", "bright_magenta")


@app.callback()
def _root() -> None:
    """Adapting by Analogy: OOD generalisation of a visuomotor diffusion policy through expert functional correspondences."""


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


@app.command()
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
    credentials: Path | None = typer.Option(None, help="with --router under access control: a folder of user:password "
                                            "files, one per role (robot, brain, expert); each service gets its role's"),
    tls_ca: Path | None = typer.Option(None, "--tls-ca", help="with a tls/ --router: the CA certificate (PEM) every "
                                       "process verifies the router with"),
    restart: RestartPolicy = RestartPolicy(),
    low_latency: bool = typer.Option(False, "--low-latency",
                                     help="keep the CPUs out of deep idle while up (/dev/cpu_dma_latency at 0; needs "
                                          "root): faster hand-offs between the services, idle CPUs spin (see "
                                          "aba/runtime/latency.py)"),
) -> None:
    """Launch every service as its own process on loopback, stream their logs and restart one that
    exits (--restart); Ctrl-C stops all."""
    from aba.runtime.latency import CpuLatencyHold, LatencyError

    if expert not in ("oracle", "web", "none"):
        raise typer.BadParameter("choose oracle, web or none", param_hint="--expert")
    signals = StopSignals()  # Ctrl-C / SIGTERM: a flag only (see aba.runtime.service.StopSignals)
    env, console_url = {}, ""
    extra: dict[str, list[str]] = {}
    if expert == "web":
        import secrets

        from services.expert.web.service import TOKEN_ENV, parse_http

        try:
            host, http_port = parse_http(expert_http)
        except ValueError as exc:
            raise typer.BadParameter(str(exc), param_hint="--expert-http") from None
        token = secrets.token_urlsafe(24)  # in the gateway's environment, not its command line; kept over restarts
        env[TOKEN_ENV] = token
        extra["expert"] = ["--expert", "web", "--http", expert_http]
        shown = f"[{host}]" if ":" in host else host
        console_url = (f"http://{shown}:{http_port}/?token={token}" if http_port else
                       "see the expert's log line 'expert console: …' (--expert-http port 0)")
    specs = [s for s in default_specs(matchers, extra) if not (expert == "none" and s.service == "expert")]
    if credentials is not None and router is None:
        raise typer.BadParameter("--credentials is for an external router: add --router", param_hint="--credentials")
    launcher = Launcher(namespace=namespace, port=port, specs=specs, router=router, credentials=credentials,
                        tls_ca=str(tls_ca) if tls_ca is not None else None,
                        sink=None if quiet else _log_sink, restart=restart, on_event=_supervision_event, env=env)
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


@app.command()
def hub(
    port: int = typer.Option(DEFAULT_PORT, min=1, max=65535, help="TCP port to listen on"),
    host: str = typer.Option("127.0.0.1", help="address to listen on (loopback unless you mean to serve a network)"),
) -> None:
    """Run the embedded Zenoh hub alone, as a router that outlives the systems attached to it
    (`aba up --router tcp/HOST:PORT`, services started by hand, tools); Ctrl-C stops it. Clients
    reconnect by themselves when it is restarted on the same port."""
    import time

    from aba.runtime.transport import hub_config, open_session, tcp_endpoint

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


# ---------------------------------------------------------------- commands of the services
from services.policy import commands as policy_commands  # noqa: E402  (light: heavy imports are inside)
from services.sim import commands as sim_commands  # noqa: E402

from . import cli_train  # noqa: E402  (aba train: light, heavy imports are inside)
from . import credentials as credentials_command  # noqa: E402  (aba credentials)

app.command("collect")(sim_commands.collect)
app.command("render")(sim_commands.render)
app.command("demo-video")(sim_commands.demo_video)
app.command("contact-sheet")(sim_commands.contact_sheet)
app.command("train")(cli_train.train)
app.command("credentials")(credentials_command.command)


@app.command()
def bank(
    task: str = typer.Option(..., help="task name; must match the checkpoint"),
    ckpt: Path | None = typer.Option(None, help="checkpoint directory [default: runs/policy/<task>]"),
    data: Path = typer.Option(Path("data"), help="directory holding <task>.zarr replay buffers"),
    indexes: bool = typer.Option(True, help="also build the matcher's sim and cv mask indexes"),
) -> None:
    """Build the ID side of a checkpoint: embedding bank, plan bank, OOD calibration, mask indexes
    and the expert gateway's proposal profile."""
    from aba.domain.embedding_bank import load_bank
    from aba.domain.ood_calibration import CALIBRATION_FILE
    from services.detector.detector import calibrate_bank
    from services.matcher.id_side import mask_index_path
    from services.matcher.index import build_index
    from services.policy.bank_builder import build_plan_bank

    policy_commands.bank(task=task, ckpt=ckpt, data=data)
    ckpt = ckpt or Path("runs") / "policy" / task
    typer.echo(f"plan bank: {build_plan_bank(ckpt)}")
    b = load_bank(ckpt)
    cal = calibrate_bank(b)
    typer.echo(f"OOD calibration: {cal.save(ckpt / CALIBRATION_FILE)} (λ = {cal.threshold:.4f} at α = {cal.alpha})")
    if indexes:
        for backend in ("sim", "cv"):
            ix = build_index(data / f"{task}.zarr", backend, out=mask_index_path(ckpt, backend))
            typer.echo(f"{backend} mask index: {mask_index_path(ckpt, backend)} ({len(ix)} rows)")
        from services.expert.proposals import PROFILE_FILE, IdProfile

        typer.echo(f"proposal profile: {IdProfile.from_dataset(data / f'{task}.zarr').save(ckpt / PROFILE_FILE)}")


@app.command("proposal-profile")
def proposal_profile(
    task: str = typer.Option(..., help="task name; the dataset is <data>/<task>.zarr"),
    ckpt: Path | None = typer.Option(None, help="checkpoint directory [default: checkpoints/<task>]"),
    data: Path = typer.Option(Path("data"), help="directory holding <task>.zarr replay buffers"),
    max_rows: int = typer.Option(3000, min=100, max=100_000, help="demonstration frames sampled"),
) -> None:
    """Build the expert gateway's proposal profile of a checkpoint (shape and colour of each ID
    object, from the checkpoint's own demonstrations) into <ckpt>/proposal-profile.npz."""
    import json

    from aba.domain.catalog import TASKS
    from services.expert.proposals import PROFILE_FILE, IdProfile, ProfileError

    if task not in TASKS:
        raise typer.BadParameter(f"unknown task {task!r} (one of {', '.join(TASKS)})", param_hint="--task")
    ckpt = ckpt or Path("checkpoints") / task
    try:
        trained_on = json.loads((ckpt / "config.json").read_text())["dataset_fingerprint"]
    except (OSError, ValueError, KeyError) as exc:
        raise typer.BadParameter(f"{ckpt}: not a checkpoint ({exc})", param_hint="--ckpt") from None
    try:
        profile = IdProfile.from_dataset(data / f"{task}.zarr", max_rows=max_rows)
    except (ProfileError, OSError, ValueError) as exc:
        raise typer.BadParameter(str(exc), param_hint="--data") from None
    if profile.task != task or profile.meta["dataset_fingerprint"] != trained_on:
        raise typer.BadParameter(f"{data / f'{task}.zarr'} (task {profile.task}, fingerprint "
                                 f"{profile.meta['dataset_fingerprint']}) is not the data {ckpt} was trained on "
                                 f"(fingerprint {trained_on}); collect it again with the checkpoint's settings",
                                 param_hint="--data")
    path = profile.save(ckpt / PROFILE_FILE)
    counts = ", ".join(f"{lb} {sum(len(a) for a in cams.values())}" for lb, cams in profile.stats.items())
    typer.echo(f"proposal profile: {path} ({counts} object views)")


bench_app = typer.Typer(help="Benchmarks of each part on this machine (prints JSON).", no_args_is_help=True)
bench_app.command("policy")(policy_commands.bench)
from . import bench_aba  # noqa: E402  (light: heavy imports are inside)

bench_app.command("aba")(bench_aba.command)
from . import bench_deploy, bench_tools  # noqa: E402  (light: heavy imports are inside)

bench_app.command("record")(bench_tools.command)
bench_app.command("deploy")(bench_deploy.command)
from . import bench_footprint  # noqa: E402  (light: heavy imports are inside)

bench_app.command("footprint")(bench_footprint.command)
from .bench_stack import command as bench_stack  # noqa: E402  (light: heavy imports are inside)

bench_app.command("stack")(bench_stack.command)
from . import bench_report  # noqa: E402  (light)

bench_app.command("report")(bench_report.command)


@bench_app.command("sim")
def bench_sim(
    demos: int = typer.Option(3, min=1, help="scripted demonstrations timed per task"),
    image_size: int = typer.Option(96, min=8, max=640, help="camera resolution (square)"),
    as_json: bool = typer.Option(False, "--json", help="print one JSON document instead of a table"),
) -> None:
    """Physics steps/s, renders/s and demonstrations/min of the simulator on this machine."""
    import json

    from services.sim.bench import run_benchmark

    result = run_benchmark(image_size=image_size, demos=demos, verbose=not as_json)
    if as_json:
        typer.echo(json.dumps(result, indent=2))


@bench_app.command("matcher")
def bench_matcher(
    data: Path = typer.Option(Path("data"), help="folder of the <task>.zarr datasets"),
    queries: int = typer.Option(50, min=1, max=10_000, help="OOD queries timed per task and backend"),
    frames: int = typer.Option(64, min=1, max=10_000, help="dataset frames the cv segmentation is scored on"),
    ood: bool = typer.Option(True, help="also score the cv segmentation on simulated frames of every condition"),
    latency: bool = typer.Option(True, help="time the matcher at the full candidate count"),
    segmentation: bool = typer.Option(True, help="score the cv backend against the simulator's masks"),
) -> None:
    """Matcher latency at the full candidate count and the cv backend's mIoU, on the datasets."""
    import json

    from .bench_matcher import run

    typer.echo(json.dumps(run(data, queries, frames, ood, latency, segmentation), indent=2))


app.add_typer(bench_app, name="bench")

from . import cli_experiments  # noqa: E402  (the experiment commands: rollout, demo, eval)

app.command()(cli_experiments.rollout)
app.command()(cli_experiments.demo)
app.command("eval")(cli_experiments.evaluate)

from .chaos import command as chaos_command  # noqa: E402  (reliability: faults, fuzz, load)

app.command("chaos")(chaos_command.chaos)

from aba.tools import cli as tools_cli  # noqa: E402  (the operator tools: light, heavy imports are inside)

app.command()(tools_cli.monitor)
app.command()(tools_cli.record)
app.command()(tools_cli.replay)


@app.command()
def summary(
    folders: list[Path] = typer.Argument(..., help="record folders (records.jsonl) and/or aba train runs (selection.jsonl)"),
    as_json: bool = typer.Option(False, "--json", help="rows as JSON instead of Markdown"),
) -> None:
    """Success per cell of record folders on any split (validation, tuning), as a Markdown table."""
    from .report.summary import main_json, summarize

    try:
        typer.echo(main_json(folders) if as_json else summarize(folders))
    except FileNotFoundError as exc:
        raise typer.BadParameter(str(exc), param_hint="FOLDERS") from None


@app.command("release-check")
def release_check(
    records: Path = typer.Option(Path("docs") / "results" / "eval" / "records.jsonl", help="RESULTS.md's records"),
    results_md: Path = typer.Option(Path("RESULTS.md"), help="the results report"),
    checkpoints: Path = typer.Option(Path("checkpoints"), help="the shipped checkpoints (one folder per task)"),
) -> None:
    """Fail unless RESULTS.md was written from test-split rollouts of the shipped checkpoints."""
    from .evaluate import read_records
    from .release import release_problems

    for path in (records, results_md):
        if not path.is_file():
            raise typer.BadParameter(f"{path}: no such file")
    problems = release_problems(read_records(records), results_md.read_text(), checkpoints)
    for p in problems[:20]:
        console.print(f"[red]✗[/] {p}", markup=True)
    if len(problems) > 20:
        console.print(f"… and {len(problems) - 20} more")
    if problems:
        raise typer.Exit(1)
    console.print(f"[green]✓[/] {results_md} comes from {records}: test-split rollouts of the shipped checkpoints")


@app.command()
def expert(
    templates: bool = typer.Option(False, "--templates", help="print the correspondence grammar and exit"),
    connect: str = typer.Option("tcp/127.0.0.1:7447", help="the system's hub or router"),
    namespace: str = typer.Option("sim0", help="key namespace of the system"),
    timeout: float = typer.Option(120.0, min=1.0, help="seconds the robot waits for you before its fallback"),
    web: str | None = typer.Option(None, "--web", metavar="HOST:PORT",
                                   help="answer in the browser console served here (e.g. 127.0.0.1:8765) instead of "
                                        "at this prompt; its URL is printed"),
) -> None:
    """Answer the robot's correspondence questions yourself (start the system with `aba up --expert none`)."""
    from aba_proto.language import TEMPLATES_HELP

    if templates:
        typer.echo(TEMPLATES_HELP)
        return
    from aba.runtime.service import StopSignals
    from aba.runtime.transport import client_config
    from services.expert.service import ExpertService
    from services.expert.terminal import TerminalExpert

    if web is not None:
        import argparse

        from services.expert.service import add_args, build

        parser = argparse.ArgumentParser()
        add_args(parser)  # the gateway's own defaults: memory, proposals from ./checkpoints
        args = parser.parse_args(["--expert", "web", "--http", web, "--timeout", str(timeout)])
        args.namespace, args.instance_id = namespace, "expert-human"
        try:
            svc = build(args, client_config(connect))
        except ValueError as exc:  # a bad address, a memory file that cannot be used
            console.print(f"[red]error:[/] {exc}")
            raise typer.Exit(2) from None
    else:
        svc = ExpertService(client_config(connect), namespace, "expert-human", backend=TerminalExpert(),
                            timeout_s=timeout)
    signals = StopSignals()  # before the service is seen alive (see aba.runtime.service.run_service)
    try:
        svc.start()
    except (TransportError, ValueError) as exc:
        console.print(f"[red]error:[/] {exc}")
        raise typer.Exit(1) from None
    console.print(f"answering as expert-human on {connect}" + (" in the browser" if web else "") + "; Ctrl-C to stop")
    svc.run_forever(signals=signals)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
