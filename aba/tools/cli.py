"""The operator tools' commands: ``aba monitor``, ``aba record``, ``aba replay`` (registered in
``aba/cli/main.py``). Exit codes: 0 done, 1 the system or the disk failed (unreachable hub, write
error), 2 usage errors and unreadable recordings."""

from __future__ import annotations

import io
import json
import time
from pathlib import Path
from typing import Any

import typer

from aba_proto.keys import DEFAULT_NAMESPACE, Keys, check_chunk

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"


def _keys(namespace: str) -> Keys:
    try:
        return Keys(check_chunk(namespace, "namespace"))
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--namespace") from None


def _session(connect: list[str], shared_memory: bool = True) -> Any:  # a zenoh.Session
    from dataclasses import replace

    from aba_runtime.transport import TransportError, client_config, open_session

    try:
        return open_session(replace(client_config(*connect), shared_memory=shared_memory))
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--connect") from None
    except TransportError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None


def monitor(
    connect: list[str] = typer.Option([DEFAULT_CONNECT], "--connect", help="the system's hub or router (repeatable)"),
    namespace: str = typer.Option(DEFAULT_NAMESPACE, help="key namespace of the system (aba/<namespace>/...)"),
    once: bool = typer.Option(False, "--once", help="listen for --window seconds, print one snapshot and exit"),
    as_json: bool = typer.Option(False, "--json", help="with --once: the snapshot as one JSON document"),
    window: float = typer.Option(3.0, min=0.2, max=600.0, help="seconds over which rates are measured"),
    interval: float = typer.Option(1.0, min=0.2, max=60.0, help="seconds between status queries and redraws"),
    max_seconds: float | None = typer.Option(None, min=0.1, help="exit after this long (for bounded runs)"),
    svg: Path | None = typer.Option(None, "--svg", help="with --once: also save the dashboard as an SVG picture"),
    foxglove: bool = typer.Option(False, "--foxglove", help="also serve the decoded channels (cameras, plots, expert "
                                  "log) live over the Foxglove WebSocket protocol"),
    foxglove_port: int = typer.Option(8765, "--foxglove-port", min=0, max=65535, help="its port (0: any free one)"),
    foxglove_host: str = typer.Option("127.0.0.1", "--foxglove-host", help="its address (0.0.0.0: every interface)"),
    image_hz: float = typer.Option(10.0, min=0.0, help="with --foxglove: camera images at most this often per camera "
                                   "(0: every one)"),
) -> None:
    """A live dashboard of a running system: services, per-key traffic, the episode in progress. Read-only."""
    from aba.tools.monitor import Monitor, render
    from aba_runtime.signals import StopSignals

    keys = _keys(namespace)
    if as_json and not once:
        raise typer.BadParameter("--json needs --once", param_hint="--json")
    endpoint = ", ".join(connect)
    # the stop handlers before anything says it is up ("foxglove: serving", "listening"): a signal
    # sent on that line ends the monitor cleanly instead of raising KeyboardInterrupt
    signals = StopSignals()
    session = _session(connect)
    bridge = None
    if foxglove:
        from aba.tools.foxglove_live import FoxgloveBridge

        try:
            bridge = FoxgloveBridge(foxglove_host, foxglove_port, image_hz=image_hz)
        except Exception as exc:  # the port is taken, the address is not this machine's
            session.close()
            typer.echo(f"error: cannot serve Foxglove on {foxglove_host}:{foxglove_port}: {exc}", err=True)
            raise typer.Exit(1) from None
        typer.echo(f"foxglove: serving {keys.root} on {bridge.url} (Foxglove: Open connection → Foxglove WebSocket)",
                   err=True)
    mon = Monitor(session, keys, window=window, on_sample=None if bridge is None else bridge.offer)
    try:
        if once:
            typer.echo(f"listening to {keys.root} on {endpoint} for {window:g} s", err=True)
            deadline = time.monotonic() + window
            mon.poll_status()
            while time.monotonic() < deadline and not signals.received:
                time.sleep(min(0.1, max(0.0, deadline - time.monotonic())))
            mon.poll_status()
            snap = mon.state.snapshot()
            if bridge is not None:
                snap["foxglove"] = bridge.stats()
            if as_json:
                typer.echo(json.dumps(snap, indent=2))
            else:
                from rich.console import Console

                Console().print(render(snap, endpoint))
            if svg is not None:
                from rich.console import Console

                shot = Console(record=True, width=140, file=io.StringIO())
                shot.print(render(snap, endpoint))
                shot.save_svg(str(svg), title=f"aba monitor — {keys.root}")
            return
        from rich.live import Live

        t0 = time.monotonic()
        with Live(render(mon.state.snapshot(), endpoint), auto_refresh=False, screen=False) as live:
            while not signals.received and (max_seconds is None or time.monotonic() - t0 < max_seconds):
                mon.poll_status()
                live.update(render(mon.state.snapshot(), endpoint), refresh=True)
                end = time.monotonic() + interval
                while time.monotonic() < end and not signals.received:
                    time.sleep(0.05)
    finally:
        mon.close()
        session.close()
        if bridge is not None:
            bridge.close()


def record(
    out: Path = typer.Option(..., "--out", help="the MCAP file to write"),
    connect: list[str] = typer.Option([DEFAULT_CONNECT], "--connect", help="the system's hub or router (repeatable)"),
    namespace: str = typer.Option(DEFAULT_NAMESPACE, help="key namespace to record (aba/<namespace>/**)"),
    keys_pattern: str | None = typer.Option(None, "--keys", help="a Zenoh key expression to record instead "
                                            "(default aba/<namespace>/**)"),
    max_mb: float | None = typer.Option(None, "--max-mb", min=0.01, help="stop once the file reaches this size "
                                        "(MB, to within one chunk)"),
    max_seconds: float | None = typer.Option(None, min=0.1, help="stop after this long"),
    decoded: bool = typer.Option(True, help="also write the decoded Foxglove channels (images, plots, expert log)"),
    flush_s: float = typer.Option(1.0, min=0.05, help="seconds between chunk flushes (what a crash can lose)"),
    image_hz: float = typer.Option(10.0, min=0.0, help="decoded camera images at most this often per camera "
                                   "(0: every one); the raw channel keeps every observation"),
    as_json: bool = typer.Option(False, "--json", help="print the result as one JSON document"),
) -> None:
    """Record every message under the namespace into an MCAP file (raw + Foxglove channels); Ctrl-C ends it cleanly."""
    import zenoh

    from aba.tools.recorder import Recorder
    from aba.tools.recording_writer import RecordWriteError
    from aba_runtime import __version__
    from aba_runtime.signals import StopSignals

    keys = _keys(namespace)
    pattern = keys_pattern or f"{keys.root}/**"
    try:
        zenoh.KeyExpr(pattern)
    except Exception as exc:
        raise typer.BadParameter(f"{pattern!r} is not a key expression: {exc}", param_hint="--keys") from None
    if out.parent and not out.parent.is_dir():
        raise typer.BadParameter(f"{out.parent}: no such directory", param_hint="--out")
    signals = StopSignals()  # installed before the session: a Ctrl-C during start-up still closes the file
    session = _session(connect)
    meta = {"namespace": keys.namespace, "endpoint": ", ".join(connect), "aba_version": __version__,
            "started_unix": f"{time.time():.3f}"}
    try:
        try:
            rec = Recorder(session, pattern, out, metadata=meta, decoded=decoded, max_mb=max_mb, flush_s=flush_s,
                           image_hz=image_hz)
        except (OSError, RecordWriteError) as exc:
            typer.echo(f"error: cannot write {out}: {exc}", err=True)
            raise typer.Exit(1) from None
        typer.echo(f"recording {pattern} from {meta['endpoint']} into {out}; Ctrl-C to stop", err=True)
        result = rec.run(lambda: signals.received, max_seconds)
    finally:
        session.close()
    summary = {"file": str(result.path), "reason": result.reason, "bytes": result.bytes,
               "seconds": round(result.seconds, 3), **result.stats.to_json(), "error": result.error}
    if as_json:
        typer.echo(json.dumps(summary, indent=2))
    else:
        s = result.stats
        typer.echo(f"{out}: {s.messages} messages on {len(s.keys)} keys, {result.bytes / 1e6:.2f} MB, "
                   f"{result.seconds:.1f} s (stopped: {result.reason}); undecodable {sum(s.undecodable.values())}, "
                   f"dropped {s.dropped}, recorded raw only (decoding behind) {s.decoded_dropped}")
    if result.error:
        typer.echo(f"error: {result.error}", err=True)
        raise typer.Exit(1)


def replay(
    file: Path = typer.Argument(..., help="a recording of `aba record`"),
    inspect: bool = typer.Option(False, "--inspect", help="list its channels, counts and duration instead"),
    connect: list[str] = typer.Option([DEFAULT_CONNECT], "--connect", help="the hub or router to publish to"),
    namespace: str | None = typer.Option(None, help="publish under aba/<namespace>/ instead of the recorded namespace"),
    rate: float = typer.Option(1.0, min=0.0, help="speed: 1 the original timing, X times faster, 0 as fast as possible"),
    wait: float = typer.Option(2.0, min=0.0, help="seconds to wait for a subscriber before the first message"),
    as_json: bool = typer.Option(False, "--json", help="print one JSON document"),
) -> None:
    """Republish a recording's raw channels with their original timing (or --rate X faster); --inspect lists it."""
    from aba.tools.recording import RecordingError
    from aba.tools.recording_reader import load_recording
    from aba.tools.replay import replay as run_replay
    from aba_runtime.signals import StopSignals

    if namespace is not None:
        _keys(namespace)
    try:
        rec = load_recording(file)
    except RecordingError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    if inspect:
        info = rec.to_json()
        if as_json:
            typer.echo(json.dumps(info, indent=2))
            return
        from rich.console import Console
        from rich.table import Table

        table = Table(title=f"{file}: {rec.messages} messages, {rec.duration_s:.2f} s, {rec.size / 1e6:.2f} MB, "
                            f"namespace {rec.namespace or '?'}, {'indexed' if rec.indexed else 'NOT indexed'}",
                      title_justify="left")
        for col in ("topic", "kind", "encoding / schema", "messages", "bytes", "duration s"):
            table.add_column(col, justify="right" if col in ("messages", "bytes", "duration s") else "left")
        for c in info["channels"]:
            table.add_row(c["topic"], c["kind"], c["schema"] or c["encoding"], str(c["messages"]), str(c["bytes"]),
                          f"{c['duration_s']:.2f}")
        Console().print(table)
        end = rec.metadata.get("aba.recording.end", {})
        if end:
            typer.echo(f"recorder: stopped by {end.get('reason', '?')}, undecodable {end.get('undecodable', '{}')}, "
                       f"dropped {end.get('dropped', '0')}")
        return
    signals = StopSignals()
    # no shared memory: a replayed payload travels in the link's bytes, so what is still on its way
    # to a subscriber when the replay exits does not refer to the exited process's shared memory
    session = _session(connect, shared_memory=False)
    try:
        if not as_json:
            raw = sum(c.count for c in rec.raw_channels)
            typer.echo(f"replaying {file} ({raw} messages, {rec.duration_s:.1f} s) at rate {rate:g}"
                       f"{f' into namespace {namespace}' if namespace else ''}; Ctrl-C to stop", err=True)
        result = run_replay(session, file, namespace=namespace, rate=rate, stop=lambda: signals.received,
                            wait_s=wait, recording=rec)
    finally:
        session.close()
    if as_json:
        typer.echo(json.dumps(result.to_json(), indent=2))
    else:
        typer.echo(f"published {result.messages} messages on {len(result.keys)} keys in {result.seconds:.1f} s"
                   f"{' (stopped)' if result.stopped else ''}")
