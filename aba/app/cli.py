"""The ``aba`` command line. Each subcommand has ``--help``; usage errors exit with code 2."""

from __future__ import annotations

import signal
import time
import zlib
from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from aba.runtime.launcher import Launcher, LaunchError, default_specs
from aba.runtime.service import StopSignals
from aba.runtime.transport import DEFAULT_PORT, TransportError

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
    for col in ("service", "instance", "pid", "state", "uptime s", "keys"):
        table.add_column(col)
    for st in launcher.statuses():
        table.add_row(st.service, st.instance_id, str(st.pid), st.state, f"{st.uptime_s:.1f}", str(len(st.keys)))
    return table


@app.command()
def up(
    check: bool = typer.Option(False, "--check", help="bring everything up, print the live services, shut down, exit 0"),
    port: int = typer.Option(DEFAULT_PORT, min=1, max=65535, help="loopback TCP port of the embedded hub"),
    namespace: str = typer.Option("sim0", help="key namespace (aba/<namespace>/...)"),
    matchers: int = typer.Option(1, min=1, max=64, help="number of matcher worker processes"),
    router: str | None = typer.Option(None, help="attach to an external zenohd (e.g. tcp/127.0.0.1:7447) instead of the embedded hub"),
    timeout: float = typer.Option(60.0, min=1.0, help="seconds to wait for every service to announce liveliness"),
    quiet: bool = typer.Option(False, "--quiet", help="do not stream the services' logs"),
    expert: str = typer.Option("oracle", help="oracle: the simulated expert; none: answer yourself with `aba expert`"),
) -> None:
    """Launch every service as its own process on loopback and stream their logs (Ctrl-C stops all)."""
    if expert not in ("oracle", "none"):
        raise typer.BadParameter("choose oracle or none", param_hint="--expert")
    signals = StopSignals()  # Ctrl-C / SIGTERM: a flag only (see aba.runtime.service.StopSignals)
    specs = [s for s in default_specs(matchers) if not (expert == "none" and s.service == "expert")]
    launcher = Launcher(namespace=namespace, port=port, specs=specs, router=router,
                        sink=None if quiet else _log_sink)
    try:
        with launcher:
            console.print(f"[bold]hub[/] {launcher.endpoint} — starting {len(launcher.specs)} processes")
            launcher.wait_ready(timeout)
            console.print(_status_table(launcher))
            if check:
                return
            console.print("[bold]all services up[/]; Ctrl-C to stop")
            while not signals.received:
                time.sleep(0.5)
                dead = [n for n, p in launcher.procs.items() if p.poll() is not None]
                if dead:
                    console.print(f"[red]process exited: {', '.join(dead)}; stopping[/]")
                    raise typer.Exit(1)
    except (LaunchError, TransportError) as exc:
        console.print(f"[red]error:[/] {exc}")
        raise typer.Exit(1) from None
    finally:
        console.print("[bold]stopped[/] all services")


# ---------------------------------------------------------------- commands of the services
from services.policy import commands as policy_commands  # noqa: E402  (light: heavy imports are inside)
from services.sim import commands as sim_commands  # noqa: E402

app.command("collect")(sim_commands.collect)
app.command("render")(sim_commands.render)
app.command("demo-video")(sim_commands.demo_video)
app.command("contact-sheet")(sim_commands.contact_sheet)
app.command("train")(policy_commands.train)


@app.command()
def bank(
    task: str = typer.Option(..., help="task name; must match the checkpoint"),
    ckpt: Path | None = typer.Option(None, help="checkpoint directory [default: runs/policy/<task>]"),
    data: Path = typer.Option(Path("data"), help="directory holding <task>.zarr replay buffers"),
    indexes: bool = typer.Option(True, help="also build the matcher's sim and cv mask indexes"),
) -> None:
    """Build the ID side of a checkpoint: embedding bank, plan bank, OOD calibration, mask indexes."""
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


bench_app = typer.Typer(help="Benchmarks of each part on this machine (prints JSON).", no_args_is_help=True)
bench_app.command("policy")(policy_commands.bench)
from . import bench_aba  # noqa: E402  (light: heavy imports are inside)

bench_app.command("aba")(bench_aba.command)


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
app.add_typer(bench_app, name="bench")


@app.command()
def rollout(
    task: str = typer.Option(..., help="sweep-trash or object-in-cup"),
    condition: str = typer.Option(..., help="one of the task's conditions (e.g. paper, pen, doritos)"),
    method: str = typer.Option("vanilla", help="vanilla | aba | policy-embed | dino-embed"),
    episodes: int = typer.Option(1, min=1, max=10_000, help="number of rollouts"),
    seed: int = typer.Option(0, min=0, help="seed of the first rollout; rollout i uses seed + i"),
    as_json: bool = typer.Option(False, "--json", help="print one JSON document (episodes, summary) on stdout"),
    video: Path | None = typer.Option(None, help="write a GIF of the first rollout here"),
    connect: str | None = typer.Option(None, help="use a running system (e.g. tcp/127.0.0.1:7447) instead of starting one"),
    namespace: str = typer.Option("sim0", help="key namespace of the system"),
    checkpoints: Path = typer.Option(Path("checkpoints"), help="policy checkpoints (one folder per task), when starting the system"),
    catalog: list[Path] | None = typer.Option(None, "--catalog", help="extra catalogue file (TOML/YAML), repeatable"),
    expert_file: list[Path] | None = typer.Option(None, "--expert-file",
                                                  help="extra oracle correspondence file (TOML/YAML), repeatable"),
    backend: str = typer.Option("sim", help="aba's OOD-side segmentation: sim (simulator masks) or cv (RGB alone)"),
    matchers: int = typer.Option(1, min=1, max=64, help="matcher worker processes, when starting the system"),
    top_m: int = typer.Option(5, min=1, max=100, help="retrieved ID observations averaged into ẑ"),
    entropy_threshold: float = typer.Option(0.6, min=0.0, help="ask the expert while the mode entropy (nats) is above"),
    expert_timeout: float = typer.Option(30.0, min=0.1, help="seconds the expert gateway waits before its fallback"),
    splice_proprio: bool = typer.Option(False, "--splice-proprio",
                                        help="ablation: ẑ with the current proprioception instead of the retrieved"),
    execute: int | None = typer.Option(None, min=1, max=64,
                                       help="actions executed per plan, every method [default: the policy's Ta]"),
    execute_intervened: int | None = typer.Option(None, min=1, max=64,
                                                  help="actions executed per plan acted on ẑ (OOD chunks of the "
                                                       "interventions) [default: 4]"),
) -> None:
    """Run closed-loop episodes through the real services and report sub-goals (and, for aba, feedback)."""
    import json
    import sys

    from rich.progress import Progress

    from aba.runtime.clients import ServiceError
    from aba.runtime.images import write_gif

    from .experiment import InputError, System, SystemOptions, check_inputs, command_line
    from .rollout import INTERVENTIONS, AbaConfig, summarise
    from .video import AnnotatedVideo

    try:
        check_inputs(task, [condition], [method], backend, catalog or [], expert_file or [])
    except InputError as exc:
        raise typer.BadParameter(str(exc)) from None
    if method == "dino-embed":  # before the system starts: a matcher building them on request stalls it
        from services.matcher.features import FeatureError, ensure_feature_banks

        try:
            ensure_feature_banks([task])
        except FeatureError as exc:
            raise typer.BadParameter(str(exc), param_hint="--method") from None
    config = AbaConfig(top_m=top_m, entropy_threshold=entropy_threshold, backend=backend, current_proprio=splice_proprio,
                       execute=execute, **({} if execute_intervened is None else {"execute_intervened": execute_intervened}))
    out = Console(stderr=True, highlight=False)
    frames: list = []
    inter = method in INTERVENTIONS
    overlay = AnnotatedVideo(checkpoints / task, task, condition, method) if video is not None else None

    def record(obs) -> None:
        if overlay is not None and not records:
            frames.append(overlay.frame(obs))

    def on_chunk(info) -> None:
        if overlay is not None and not records:
            overlay.update(info)

    records: list = []
    options = SystemOptions(checkpoints=checkpoints, catalog=catalog or [], expert_file=expert_file or [],
                            matchers=matchers, expert_timeout=expert_timeout, preload=(task,) if inter else (),
                            namespace=namespace, connect=connect, log_path=Path("runs") / "rollout-services.log")
    try:
        with System(options) as system, Progress(console=out, transient=as_json) as bar:
            job = bar.add_task(f"{task}/{condition} {method}", total=episodes)
            for i in range(episodes):
                rec = system.episode(task, condition, seed + i, method, config, on_obs=record, on_chunk=on_chunk)
                records.append(rec)
                if not as_json:
                    flags = " ".join(f"{k}={'✓' if v else '✗'}" for k, v in rec.subgoals.items())
                    fb = f" feedback={rec.feedback_requests} ood={rec.ood_chunks}/{rec.chunks}" if inter else ""
                    out.print(f"seed {rec.seed}: {flags} success={rec.success} steps={rec.steps}{fb}")
                bar.advance(job)
    except (LaunchError, TransportError, ServiceError) as exc:
        out.print(f"[red]error:[/] {exc}")
        raise typer.Exit(1) from None
    summary = summarise(records)
    if video is not None and frames:
        write_gif(frames, video)
        out.print(f"video: {video}")
    if as_json:
        from dataclasses import asdict

        doc = {"task": task, "condition": condition, "method": method, "backend": backend if method == "aba" else "",
               "command": command_line(),
               "config": asdict(config), "episodes": [r.to_json() for r in records],
               "summary": {"success_rate": summary.success_rate, **{f"subgoal_{k}": v for k, v in summary.subgoal_rates.items()},
                           "episodes": summary.episodes, "mean_steps": summary.mean_steps,
                           "mean_feedback_requests": summary.mean_feedback_requests,
                           "feedback_per_step": summary.feedback_per_step, "ood_chunk_rate": summary.ood_chunk_rate}}
        sys.stdout.write(json.dumps(doc) + "\n")
    else:
        rates = "  ".join(f"{k}: {v:.0%}" for k, v in summary.subgoal_rates.items())
        out.print(f"[bold]{task}/{condition} {method}[/]: success {summary.success_rate:.0%} over {summary.episodes}  ({rates})")


@app.command()
def demo(
    episodes: int = typer.Option(5, min=1, max=100, help="episodes per condition and method"),
    seed: int = typer.Option(1000, min=0, help="seed of the first episode"),
    out: Path = typer.Option(Path("runs") / "demo", help="folder for demo.json, the GIFs and the services' log"),
    checkpoints: Path = typer.Option(Path("checkpoints"), help="checkpoints (one folder per task)"),
) -> None:
    """The main job: Vanilla vs ABA on one novel-object condition per task, with the oracle expert."""
    from aba.runtime.clients import ServiceError

    from .demo import run_demo

    try:
        run_demo(episodes=episodes, seed=seed, out=out, checkpoints=checkpoints, console=console)
    except (LaunchError, TransportError, ServiceError) as exc:
        console.print(f"[red]error:[/] {exc}")
        raise typer.Exit(1) from None


@app.command("eval")
def evaluate(
    tasks: list[str] | None = typer.Option(None, "--tasks", help="task(s) [default: both]"),
    conditions: list[str] | None = typer.Option(None, "--conditions", help="condition(s) [default: all of each task]"),
    methods: list[str] | None = typer.Option(None, "--methods",
                                             help="vanilla, policy-embed, dino-embed, aba, aba-cv [default: all]"),
    episodes: int = typer.Option(10, min=1, max=1000, help="rollouts per condition and method (the paper: 10)"),
    seed: int = typer.Option(1000, min=0, help="seed of the first rollout (the same seeds for every method)"),
    workers: int = typer.Option(2, min=1, max=16, help="parallel worker processes, each with its own services"),
    out: Path = typer.Option(Path("runs") / "eval", help="folder of records.jsonl and the services' logs"),
    checkpoints: Path = typer.Option(Path("checkpoints"), help="checkpoints (one folder per task)"),
    catalog: list[Path] | None = typer.Option(None, "--catalog", help="extra catalogue file (TOML/YAML), repeatable"),
    expert_file: list[Path] | None = typer.Option(None, "--expert-file", help="extra oracle correspondence file"),
    report: bool = typer.Option(False, "--report", help="then write RESULTS.md, tables and plots from the records"),
    report_only: bool = typer.Option(False, "--report-only", help="only write the report from existing records"),
    results_md: Path = typer.Option(Path("RESULTS.md"), help="where --report writes the results report"),
    figures: Path = typer.Option(Path("docs") / "results" / "eval", help="where --report writes PNGs and CSVs"),
    max_minutes: float | None = typer.Option(None, min=0.1, help="stop (resumably) after this long"),
    lambda_q: float | None = typer.Option(None, min=0.001, help="the matcher's proprioceptive filter radius λ_q (m)"),
    top_m: int | None = typer.Option(None, min=1, max=100,
                                     help="ablation: retrieved ID observations averaged into ẑ [default: 5]"),
    entropy_threshold: float | None = typer.Option(None, min=0.0,
                                                   help="ablation: mode entropy (nats) above which ABA asks [default: 0.6]"),
    execute: int | None = typer.Option(None, min=1, max=64,
                                       help="actions executed per plan, every method [default: the policy's Ta]"),
    execute_intervened: int | None = typer.Option(None, min=1, max=64,
                                                  help="actions executed per plan acted on ẑ (OOD chunks of the "
                                                       "interventions) [default: 4]"),
) -> None:
    """The paper's protocol: every condition × method × N rollouts through the real services; resumable."""
    from aba.domain.catalog import TASKS

    from .evaluate import METHOD_VARIANTS, plan_jobs, read_invocations, read_records, run_eval
    from .experiment import InputError, check_inputs, command_line

    tasks = tasks or list(TASKS)
    variants = methods or list(METHOD_VARIANTS)
    try:
        bad = [m for m in variants if m not in METHOD_VARIANTS]
        if bad:
            raise InputError(f"unknown method(s) {bad}; choose from {', '.join(METHOD_VARIANTS)}")
        for t in tasks:
            check_inputs(t, [], [], "sim", catalog or [], expert_file or [])
        from aba.domain.catalog import load_catalog

        cat = load_catalog(catalog or [])
        known = {c.name for t in tasks for c in cat.conditions_for(t)}
        unknown = [c for c in (conditions or []) if c not in known]
        if unknown:
            raise InputError(f"unknown condition(s) {unknown} for {tasks}; valid: {', '.join(sorted(known))}")
    except InputError as exc:
        raise typer.BadParameter(str(exc)) from None
    jobs = plan_jobs(tasks, conditions, variants, episodes, seed, catalog or [])

    def _interrupt(*_: object) -> None:
        raise KeyboardInterrupt  # SIGTERM stops the evaluation like Ctrl-C: workers ended, records kept

    signal.signal(signal.SIGTERM, _interrupt)
    if not report_only:
        try:
            records = run_eval(jobs, out, workers, checkpoints, catalog or [], expert_file or [], console=console,
                               max_wall_s=None if max_minutes is None else max_minutes * 60, lambda_q=lambda_q,
                               top_m=top_m, entropy_threshold=entropy_threshold, execute=execute,
                               execute_intervened=execute_intervened)
        except RuntimeError as exc:
            console.print(f"[red]{exc}[/]")
            raise typer.Exit(1) from None
        console.print(f"{len(records)} rollouts in {out / 'records.jsonl'}")
    if report or report_only:
        from .report import write_report

        # --report-only: every record of the chosen tasks/conditions/methods, whatever its seed
        # (e.g. 20 rollouts for some methods, 10 for others, from two invocations into one --out)
        cells = {(j.task, j.condition, j.variant) for j in jobs}
        wanted = {j.key for j in jobs}
        records = [r for r in read_records(out / "records.jsonl")
                   if (r["key"] in wanted) or (report_only and (r["task"], r["condition"], r["variant"]) in cells)]
        if not records:
            raise typer.BadParameter(f"no records in {out / 'records.jsonl'}", param_hint="--out")
        path = write_report(records, results_md, figures, command=command_line(),
                            invocations=read_invocations(out))
        console.print(f"report: {path}; figures and tables in {figures}")


@app.command()
def expert(
    templates: bool = typer.Option(False, "--templates", help="print the correspondence grammar and exit"),
    connect: str = typer.Option("tcp/127.0.0.1:7447", help="the system's hub or router"),
    namespace: str = typer.Option("sim0", help="key namespace of the system"),
    timeout: float = typer.Option(120.0, min=1.0, help="seconds the robot waits for you before its fallback"),
) -> None:
    """Answer the robot's correspondence questions yourself (start the system with `aba up --expert none`)."""
    from aba_proto.language import TEMPLATES_HELP

    if templates:
        typer.echo(TEMPLATES_HELP)
        return
    from aba.runtime.transport import client_config
    from services.expert.service import ExpertService
    from services.expert.terminal import TerminalExpert

    svc = ExpertService(client_config(connect), namespace, "expert-human", backend=TerminalExpert(), timeout_s=timeout)
    try:
        svc.start()
    except TransportError as exc:
        console.print(f"[red]error:[/] {exc}")
        raise typer.Exit(1) from None
    console.print(f"answering as expert-human on {connect}; Ctrl-C to stop")
    svc.run_forever()


def main() -> None:
    app()


if __name__ == "__main__":
    main()
