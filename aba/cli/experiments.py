"""The experiment commands of the ``aba`` CLI: ``rollout`` and ``demo``.

The control loop's options come from :class:`aba.loop.episode.AbaConfig` (:mod:`aba.cli.options`),
the method names from :mod:`aba_domain.methods`.
"""

from __future__ import annotations

import contextlib
import json
import signal
import sys
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import typer
from rich.console import Console

from aba.cli.options import with_settings
from aba.loop.episode import AbaConfig, EpisodeRecord, summarise
from aba.system import (
    POLICY_BACKENDS,
    InputError,
    System,
    SystemOptions,
    check_inputs,
    command_line,
    policy_backend,
)
from aba_domain import methods
from aba_runtime.clients import ServiceError
from aba_runtime.launcher import LaunchError
from aba_runtime.retry import RetryPolicy
from aba_runtime.supervision import RestartPolicy
from aba_runtime.transport import TransportError

console = Console(highlight=False)
METHOD_HELP = ", ".join(methods.NAMES)


def _ensure_features(method: str, task: str) -> None:
    """Build the frozen-feature ID bank before the system starts: a matcher building it on its
    first request would hold every request behind it."""
    if methods.get(method).needs_features:
        from services.matcher.feature_bank import ensure_feature_banks
        from services.matcher.features import FeatureError

        try:
            ensure_feature_banks([task])
        except FeatureError as exc:
            raise typer.BadParameter(str(exc), param_hint="--method") from None


def _rollout_document(task: str, condition: str, method: str, config: AbaConfig, records: list[EpisodeRecord],
                      planned: int, error: str | None, pool: dict | None = None, policy: str = "aba") -> dict:
    """The ``--json`` document: every finished episode, their summary, what stopped the run early,
    and the matcher pool's accounting of its requests (``MatcherPool.accounting``)."""
    s = summarise(records)
    return {"task": task, "condition": condition, "method": method, "backend": methods.get(method).backend,
            "policy_backend": policy,
            "command": command_line(), "config": asdict(config), "episodes": [r.to_json() for r in records],
            "planned_episodes": planned, "error": error, "matcher_pool": pool,
            "summary": {"success_rate": s.success_rate, **{f"subgoal_{k}": v for k, v in s.subgoal_rates.items()},
                        "episodes": s.episodes, "mean_steps": s.mean_steps,
                        "mean_feedback_requests": s.mean_feedback_requests, "feedback_per_step": s.feedback_per_step,
                        "ood_chunk_rate": s.ood_chunk_rate}}


def _stopped_by(exc: BaseException, records: list[EpisodeRecord], episodes: int, seed: int, started: bool) -> str:
    """What stopped ``aba rollout`` early, in words (for the message and the JSON's ``error``)."""
    if isinstance(exc, KeyboardInterrupt):
        what = "interrupted"
    elif isinstance(exc, LaunchError | TransportError | ServiceError):
        what = str(exc)
    else:  # an unexpected failure: still keep what finished, and name it
        what = f"{type(exc).__name__}: {exc}"
    if not started:
        return f"the system did not come up: {what}"
    i = len(records)
    return f"episode {i + 1} of {episodes} (seed {seed + i}) did not finish: {what}"


def _check_rollout_inputs(task: str, condition: str, method: str, catalog: list[Path], expert_file: list[Path],
                          connect: str | None, starting: dict[str, bool]) -> None:
    """Bad input exits 2 with what to do. With ``--connect`` the options that shape the services
    this command would start are refused (the running system's services are used as they are),
    and the condition is the connected sim's to know (it refuses one it lacks, with the hint)."""
    if connect is not None:
        given = [flag for flag, on in {"--catalog": bool(catalog), "--expert-file": bool(expert_file), **starting}.items()
                 if on]
        if given:
            raise typer.BadParameter(f"{', '.join(given)} configure the services this command starts; with --connect "
                                     "the running system's are used as they are: give them to `aba up` instead",
                                     param_hint="--connect")
    try:
        check_inputs(task, [condition] if connect is None else [], [method], catalog, expert_file)
    except InputError as exc:
        raise typer.BadParameter(str(exc)) from None


@with_settings(RetryPolicy, param="retry")
@with_settings(RestartPolicy, param="restart")
@with_settings(AbaConfig)
def rollout(
    task: str = typer.Option(..., help="sweep-trash or object-in-cup"),
    condition: str = typer.Option(..., help="one of the task's conditions (e.g. paper, pen, doritos)"),
    method: str = typer.Option("vanilla", help=METHOD_HELP),
    episodes: int = typer.Option(1, min=1, max=10_000, help="number of rollouts"),
    seed: int = typer.Option(0, min=0, help="seed of the first rollout; rollout i uses seed + i"),
    as_json: bool = typer.Option(False, "--json", help="print one JSON document (episodes, summary) on stdout, "
                                 "also when the run stops early (then with its error)"),
    out_file: Path | None = typer.Option(None, "--out", help="append each episode's record to this JSON-lines file "
                                         "as it finishes (flushed and fsynced)"),
    video: Path | None = typer.Option(None, help="write a GIF of the first rollout here"),
    connect: str | None = typer.Option(None, help="use a running system (e.g. tcp/127.0.0.1:7447) instead of starting one"),
    namespace: str = typer.Option("sim0", help="key namespace of the system"),
    checkpoints: Path | None = typer.Option(None, help="policy checkpoints (one folder per task), when starting the "
                                            "system [default: the policy backend's, checkpoints/ or checkpoints/lerobot/]"),
    policy: str = typer.Option("aba", "--policy-backend", help=f"the policy ABA steers: {' or '.join(POLICY_BACKENDS)} "
                               "(LeRobot's diffusion policy, served from LeRobot's environment: make lerobot-env)"),
    catalog: list[Path] | None = typer.Option(None, "--catalog", help="extra catalogue file (TOML/YAML) or folder, "
                                              "repeatable, when starting the system"),
    expert_file: list[Path] | None = typer.Option(None, "--expert-file", help="extra oracle correspondence file "
                                                  "(TOML/YAML) or folder, repeatable, when starting the system"),
    matchers: int = typer.Option(1, min=1, max=64, help="matcher worker processes, when starting the system"),
    expert_timeout: float = typer.Option(30.0, min=0.1, help="seconds the expert gateway waits before its fallback"),
    config: AbaConfig = AbaConfig(),
    restart: RestartPolicy = RestartPolicy(),
    retry: RetryPolicy = RetryPolicy(),
) -> None:
    """Run closed-loop episodes through the real services and report sub-goals (and, for aba, feedback).

    A service that dies is restarted (--restart, when this command starts the system) and the
    episode in progress goes on: its repeatable queries are retried within --retry-deadline; a
    lost sim ends that episode ("sim lost") and the next one starts once it is back.
    Every finished episode is kept whatever fails later: streamed to ``--out`` as it finishes, and
    in the ``--json`` document with the reason the run stopped; the exit code is 1 when the run
    stopped early or an episode ended on a service error (130 when interrupted)."""
    from aba.video import AnnotatedVideo

    _check_rollout_inputs(task, condition, method, catalog or [], expert_file or [], connect,
                          {"--matchers": matchers != 1, "--expert-timeout": expert_timeout != 30.0,
                           "--restart": restart != RestartPolicy(), "--policy-backend": policy != "aba"})
    try:
        checkpoints, policy_python = policy_backend(policy, checkpoints)
    except InputError as exc:
        raise typer.BadParameter(str(exc), param_hint="--policy-backend") from None
    _ensure_features(method, task)
    overlay = AnnotatedVideo(checkpoints / task, task, condition, method) if video is not None else None
    options = SystemOptions(checkpoints=checkpoints, catalog=catalog or [], expert_file=expert_file or [],
                            matchers=matchers, expert_timeout=expert_timeout,
                            preload=(task,) if methods.get(method).intervenes else (), namespace=namespace,
                            connect=connect, log_path=Path("runs") / "rollout-services.log", restart=restart,
                            retry=retry, policy_python=policy_python)

    def _interrupt(*_: object) -> None:
        raise KeyboardInterrupt  # SIGTERM stops the rollout like Ctrl-C: services ended, records kept

    signal.signal(signal.SIGTERM, _interrupt)
    run = _Run(task, condition, method, config, episodes, seed, Console(stderr=True, highlight=False), overlay,
               policy=policy)
    run.run(options, out_file, quiet=as_json)
    run.finish(out_file, video, as_json)


@dataclass
class _Run:
    """One ``aba rollout``: its episodes, each kept as it finishes, and what stopped it early."""

    task: str
    condition: str
    method: str
    config: AbaConfig
    episodes: int
    seed: int
    out: Console
    overlay: Any = None  # the first episode's video (aba.video.AnnotatedVideo)
    policy: str = "aba"  # the policy backend (aba.system.POLICY_BACKENDS)
    records: list[EpisodeRecord] = field(default_factory=list)
    frames: list = field(default_factory=list)
    error: str | None = None
    interrupted: bool = False
    pool: dict | None = None

    def _watching(self) -> bool:  # the video shows the first rollout
        return self.overlay is not None and not self.records

    def run(self, options: SystemOptions, out_file: Path | None, quiet: bool) -> None:
        """Every episode, each streamed to ``out_file`` as it finishes; whatever fails, the
        finished ones are kept and the reason is noted."""
        from rich.progress import Progress

        from aba.records import repair_records, write_line

        if out_file is not None:
            out_file.parent.mkdir(parents=True, exist_ok=True)
            repair_records(out_file)  # a line torn by an earlier crash: new lines start on a fresh one
        started = False
        with contextlib.ExitStack() as stack:
            sink = stack.enter_context(out_file.open("a")) if out_file is not None else None
            try:
                system = stack.enter_context(System(options))
                started = True
                bar = stack.enter_context(Progress(console=self.out, transient=quiet))
                job = bar.add_task(f"{self.task}/{self.condition} {self.method}", total=self.episodes)
                for i in range(self.episodes):
                    rec = system.episode(self.task, self.condition, self.seed + i, self.method, self.config,
                                         on_obs=lambda o: self.frames.append(self.overlay.frame(o))
                                         if self._watching() else None,
                                         on_chunk=lambda c: self.overlay.update(c) if self._watching() else None)
                    self.records.append(rec)
                    if sink is not None:
                        write_line(sink, {**rec.to_json(), "variant": self.method})
                    if not quiet:
                        self._print(rec)
                    bar.advance(job)
            except Exception as exc:  # whatever fails, the finished episodes are kept and reported
                self.error = _stopped_by(exc, self.records, self.episodes, self.seed, started)
                if not isinstance(exc, LaunchError | TransportError | ServiceError):
                    self.out.print(traceback.format_exc(), markup=False)
            except KeyboardInterrupt as exc:
                self.error, self.interrupted = _stopped_by(exc, self.records, self.episodes, self.seed, started), True
            if started and system.pool is not None:
                self.pool = system.pool.accounting()

    def _print(self, rec: EpisodeRecord) -> None:
        flags = " ".join(f"{k}={'✓' if v else '✗'}" for k, v in rec.subgoals.items())
        fb = (f" feedback={rec.feedback_requests} ood={rec.ood_chunks}/{rec.chunks}"
              if methods.get(self.method).intervenes else "")
        self.out.print(f"seed {rec.seed}: {flags} success={rec.success} steps={rec.steps}{fb}")

    def finish(self, out_file: Path | None, video: Path | None, as_json: bool) -> None:
        """The video, the JSON document or the summary line, and the exit code (1: stopped early
        or an episode ended on a service error; 130: interrupted)."""
        from aba_runtime.images import write_gif

        out = self.out
        if video is not None and self.frames:
            write_gif(self.frames, video)
            out.print(f"video: {video}")
        if as_json:
            doc = _rollout_document(self.task, self.condition, self.method, self.config, self.records,
                                    self.episodes, self.error, self.pool, self.policy)
            sys.stdout.write(json.dumps(doc) + "\n")
            sys.stdout.flush()
        else:
            s = summarise(self.records)
            rates = "  ".join(f"{k}: {v:.0%}" for k, v in s.subgoal_rates.items())
            out.print(f"[bold]{self.task}/{self.condition} {self.method}[/]: success {s.success_rate:.0%} over "
                      f"{s.episodes}  ({rates})")
        errored = [r for r in self.records if r.reason.startswith("error")]
        kept = f"{len(self.records)} finished episode(s) kept" + (f" in {out_file}" if out_file is not None else "")
        if errored:
            out.print("[red]error:[/] ", end="")
            out.print(f"{len(errored)} of {len(self.records)} finished episodes ended on a service error, first "
                      f"seed {errored[0].seed}: {errored[0].reason}", markup=False, soft_wrap=True)
        if self.error is not None:
            out.print("[red]error:[/] ", end="")
            out.print(f"{self.error}; {kept}", markup=False, soft_wrap=True)
            raise typer.Exit(130 if self.interrupted else 1)
        if errored:
            raise typer.Exit(1)


def demo(
    episodes: int = typer.Option(5, min=1, max=100, help="episodes per condition and method"),
    seed: int = typer.Option(1000, min=0, help="seed of the first episode"),
    out: Path = typer.Option(Path("runs") / "demo", help="folder for demo.json, the GIFs and the services' log"),
    checkpoints: Path = typer.Option(Path("checkpoints"), help="checkpoints (one folder per task)"),
) -> None:
    """The main job: Vanilla vs ABA on one novel-object condition per task, with the oracle expert."""
    from aba.demo import run_demo

    try:
        run_demo(episodes=episodes, seed=seed, out=out, checkpoints=checkpoints, console=console)
    except (LaunchError, TransportError, ServiceError) as exc:
        console.print(f"[red]error:[/] {exc}")
        raise typer.Exit(1) from None
