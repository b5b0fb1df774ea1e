"""``aba bench report``: ``BENCHMARKS.md`` generated from the measured benchmark documents in
``docs/results/bench-*.json``, each with what it measured, where and with which command, and
issue 18's targets as checks. Nothing is typed by hand: a number in the report is one from a
file, and a file that is missing is said to be missing.

Targets (issue 18): transport of the distributed loop over the in-process one ≤ 1 ms per control
step at p99 on the embedded hub; action chunk (encode + 8 DDIM steps) p50 ≤ 25 ms on one thread;
nominal control ≥ 30 Hz including rendering; one whole system ≤ 2.5 GiB; each extra matcher
worker ≤ 400 MiB; small-message decode (MatchReply, OODVerdict) ≤ 10 µs.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import typer

RESULTS = Path("docs/results")


def _check(ok: bool | None) -> str:
    return "–" if ok is None else ("✓" if ok else "✗")


def _row(*cells: object) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"


def _stack(d: dict[str, Any]) -> tuple[list[str], list[tuple[str, str, bool | None]]]:
    lines = [f"Machine: {d['machine']['cpus']} CPUs, load average {d['machine']['loadavg_start'][0]:.2f} at the start "
             f"and {d['machine']['loadavg_end'][0]:.2f} at the end; split: {d['split']}; "
             f"{len(d['plan'])} episodes per mode.", "",
             _row("mode", "nominal Hz", "OOD Hz", "nominal ms/step p50 / p99", "OOD ms/step p50 / p99",
                  "OOD chunk p50 ms: encode / detect / match / act / sim / hand-offs"),
             _row(*["---"] * 6)]
    for mode, m in d["modes"].items():
        if "skipped" in m:
            lines.append(_row(mode, m["skipped"], "", "", "", ""))
            continue
        st = m["stages"]
        nom, ood = st.get("nominal", {}), st.get("ood", {})

        def step(s: dict) -> str:
            return f"{s['per_step_ms']['p50']:.1f} / {s['per_step_ms']['p99']:.1f}" if s else "–"

        stages = " / ".join(f"{ood['per_chunk_ms'].get(k, {}).get('p50', 0):.1f}"
                            for k in ("encode", "detect", "match", "act", "sim", "handoff")) if ood else "–"
        lines.append(_row(mode, nom.get("control_hz", "–"), ood.get("control_hz", "–"), step(nom), step(ood), stages))
    lines += ["", "Transport per control step (the distributed loop minus the in-process one, ms; paired chunk by "
              "chunk where the modes ran the same chunks; a chunk's difference is divided by its control steps, "
              "and OOD chunks are short, so the whole chunk's difference is shown too):", "",
              _row("mode", "paired p50", "paired p99", "nominal p50 / p99", "OOD p50 / p99", "per whole chunk p50 / p99"),
              _row(*["---"] * 6)]
    for mode, t in d.get("transport_ms_per_step", {}).items():
        pp, pc = t.get("paired_per_step_ms", {}), t.get("paired_per_chunk_ms", {})
        lines.append(_row(mode, pp.get("p50", "–"), pp.get("p99", "–"),
                          *[f"{t[k]['p50']} / {t[k]['p99']}" if k in t else "–" for k in ("nominal", "ood")],
                          f"{pc['p50']} / {pc['p99']}" if pc else "–"))
    lines += _measured_transport(d)
    worst = d.get("transport_ms_per_step", {}).get("hub", {}).get("worst_chunks")
    if worst:
        stages = sorted({k for w in worst for k in w["stage_diff_ms"]})
        lines += ["", "The hub's chunks that differ most per step (the tail), each stage's difference in ms:", "",
                  _row("chunk", "steps", "OOD", "per step", *stages), _row(*["---"] * (4 + len(stages)))]
        lines += [_row(w["chunk"], w["steps"], "yes" if w["ood"] else "no", w["per_step_ms"],
                       *[w["stage_diff_ms"].get(k, "–") for k in stages]) for w in worst]
    lines += ["", "CPU seconds per control step and peak RSS (MiB) per process:", "",
              _row("mode", "CPU s / step", "peak RSS MiB"), _row("---", "---", "---")]
    for mode, m in d["modes"].items():
        if "skipped" not in m:
            lines.append(_row(mode, ", ".join(f"{k} {v:.4f}" for k, v in m["cpu_s_per_step"].items()),
                              ", ".join(f"{k} {v:.0f}" for k, v in m["peak_rss_mb"].items())))
    how = ", CPUs held out of deep idle (--low-latency)" if d.get("low_latency") else ""
    checks = []
    for mode, loop in (("hub", "query loop"), ("handoff", "hand-off loop")):
        t = d.get("transport_ms_per_step", {}).get(mode)
        if t is None:
            continue
        paired_p99 = t.get("paired_per_step_ms", {}).get("p99")
        measured_p99 = t.get("measured", {}).get("per_step_ms", {}).get("p99")
        checks += [(f"transport over the in-process loop ≤ 1 ms per control step at p99 (embedded hub, {loop}, "
                    f"paired{how})", f"{paired_p99} ms" if paired_p99 is not None else "not measured",
                    None if paired_p99 is None else paired_p99 <= 1.0),
                   (f"transport measured in the loop ≤ 1 ms per control step at p99 (embedded hub, {loop}{how})",
                    f"{measured_p99} ms" if measured_p99 is not None else "not measured",
                    None if measured_p99 is None else measured_p99 <= 1.0)]
    nominal_hz = d["modes"].get("hub", {}).get("stages", {}).get("nominal", {}).get("control_hz")
    checks += [(f"nominal control ≥ 30 Hz including rendering (embedded hub{how})",
               f"{nominal_hz} Hz" if nominal_hz is not None else "not measured",
               None if nominal_hz is None else nominal_hz >= 30.0)]
    return lines, checks


def _measured_transport(d: dict[str, Any]) -> list[str]:
    """The transport measured in the loop (round trips minus the services' server timings) and
    the floor under it, where the document has them."""
    rows = [(mode, t["measured"]) for mode, t in d.get("transport_ms_per_step", {}).items()
            if t.get("measured", {}).get("per_step_ms")]
    lines: list[str] = []
    if rows:
        stages = ("encode", "detect", "match", "act", "sim", "handoff")
        lines += ["", "Transport measured in the loop itself (each call's round trip minus the service's own time, "
                  "which every reply and observation carries: the hops, queues and hand-offs alone; a chunk's sum "
                  "divided by its control steps, each step counted once, ms). In the hand-off loop (handoff) a "
                  "chunk is one chain: each hop's own time is its stage's, and what the chain took beyond them is "
                  "its `handoff` stage; its first chunk's encode and verdict, the expert's questions and the "
                  "matches they bring are queries, as in the query loop (hub). `no expert`: the steps of the "
                  "chunks that asked the expert nothing (a question adds its own round trip, and the first "
                  "match's, to its chunk):", "",
                  _row("mode", "per control step p50 / p99", "nominal p50 / p99", "OOD p50 / p99",
                       "no expert p50 / p99 (chunks with a question)", "per chunk p50 / p99",
                       "per call p50: " + " / ".join(stages)), _row(*["---"] * 7)]
        for mode, m in rows:
            pair = [f"{m[k]['p50']} / {m[k]['p99']}" if k in m else "–"
                    for k in ("per_step_ms", "nominal", "ood", "no_expert", "per_chunk_ms")]
            if "expert_chunks" in m:
                pair[3] += f" ({m['expert_chunks']})"
            lines.append(_row(mode, *pair, " / ".join(str(m["per_call_ms"].get(k, {}).get("p50", "–")) for k in stages)))
    floor, hub = d.get("floor_ms"), d.get("transport_ms_per_step", {}).get("hub", {}).get("measured", {})
    if floor and hub.get("ood_chunk_calls_p50"):
        calls, steps = hub["ood_chunk_calls_p50"], hub["ood_chunk_steps_p50"]
        idle = floor.get("gap_40ms", {})
        lines += ["", f"The floor: an empty query to an echo process on the hub (no project code) took "
                  f"{floor['gap_0ms']['p50']} ms p50 / {floor['gap_0ms']['p99']} ms p99 back to back, and "
                  f"{idle['p50']} / {idle['p99']} ms after a 40 ms pause, as the loop's processes pause while the "
                  f"sim renders. An OOD chunk made {calls:g} calls, each waiting for the one before, over "
                  f"{steps:g} control steps (medians): its transport cannot be below {calls:g} × {idle['p50']} / "
                  f"{steps:g} = {calls * idle['p50'] / steps:.3f} ms per control step at the median, whatever the "
                  f"services do; with one in a hundred of those empty exchanges taking {idle['p99']} ms, "
                  f"the tail is bound higher still."]
        if hub.get("expert_chunk_calls_p50") and hub.get("expert_chunk_steps_p50"):
            q_calls, q_steps, share = hub["expert_chunk_calls_p50"], hub["expert_chunk_steps_p50"], hub["expert_steps_share"]
            lines += ["", f"The query loop's chunks with a question to the expert ({hub['expert_chunks']} chunks, "
                      f"{100 * share:.1f}% of the control steps) made {q_calls:g} calls over {q_steps:g} control steps "
                      f"(medians): the question and "
                      f"the match it brings come on top of the chunk's own. At the same floor such a chunk cannot "
                      f"carry less than {q_calls:g} × {idle['p50']} / {q_steps:g} = {q_calls * idle['p50'] / q_steps:.3f} "
                      f"ms per control step at the median"
                      + ("; with more than 1% of the control steps in them, they alone can set the p99 over all "
                         "control steps." if share > 0.01 else ".")]
    chain = d.get("floor_chain_ms")
    if chain and hub.get("ood_chunk_steps_p50"):
        steps, idle = hub["ood_chunk_steps_p50"], chain["gap_40ms"]
        lines += ["", f"{chain['legs']} exchanges as hand-offs: an empty put passed on through "
                  f"{chain['legs'] - 1} relay processes and back to the sender ({chain['legs']} one-way legs, each "
                  f"through the hub) took {chain['gap_0ms']['p50']} / {chain['gap_0ms']['p99']} ms back to back and "
                  f"{idle['p50']} / {idle['p99']} ms after the 40 ms pause: a loop in which each service sends its "
                  f"result on to the next (the sim's observation to the policy, its embedding to the detector, the "
                  f"verdict to the matcher, ẑ to the policy, the plan to the sim) could carry as little as "
                  f"{idle['p50']} / {steps:g} = {idle['p50'] / steps:.3f} ms per control step at the median and "
                  f"{idle['p99'] / steps:.3f} ms at p99 over an OOD chunk; the controller's queries, one round trip "
                  f"each, cannot."]
        working = d.get("floor_working_ms")
        if working:
            worked = working["gap_40ms"]
            hops = ", ".join(f"{hop} {ms:g}" for hop, ms in working["work_ms"].items())
            lines += ["", f"The same {working['legs']} legs with each relay computing as long as the hop it stands for "
                      f"first (ms: {hops}; numpy over 2 MiB), its work left out, after the same pause: "
                      f"{worked['p50']} / {worked['p99']} ms, {worked['p50'] / steps:.3f} ms per control step at the "
                      f"median and {worked['p99'] / steps:.3f} ms at p99 over an OOD chunk. While one process works "
                      f"the others and the hub go idle, and its hand-on wakes them: the floor of a dataflow whose "
                      f"hops do work, as the loop's do."]
        handoff = d.get("transport_ms_per_step", {}).get("handoff", {}).get("measured", {})
        if handoff.get("ood") and hub.get("ood"):
            lines += ["", f"The hand-off loop (handoff) is that loop, with real payloads and the controller still "
                      f"deciding each chunk (one more leg): {handoff['ood']['p50']} / {handoff['ood']['p99']} ms per "
                      f"control step over its OOD chunks, against {hub['ood']['p50']} / {hub['ood']['p99']} ms for "
                      f"the query loop in the same run."]
    lines += _segments(d)
    return lines


def _segments(d: dict[str, Any]) -> list[str]:
    """Where the hand-off chains' transport went, segment by segment, where the document has it."""
    lines: list[str] = []
    for mode, t in d.get("transport_ms_per_step", {}).items():
        seg = dict(t.get("measured", {}).get("chain_segments_us", {}))
        explained = seg.pop("explained", None)
        if not seg:
            continue
        lines += ["", f"Where the chains' transport went ({mode}; µs over the chains that had the segment; stamps on "
                  "the host's monotonic clock, `aba_proto.timing.chain_segments`): a leg `a→b` runs from a's put to "
                  "b's arrival (the put, Zenoh's queues, the hub, the wake-up), `wait@hop` from a hop's arrival to "
                  "its work (the sim's physics thread), `encode@controller` and `wake@controller` are the "
                  "controller's encoding of the chain and its decoding of the result and thread hand-off"
                  + (f"; together {100 * explained:.0f}% of the `handoff` stage" if explained is not None else "")
                  + ":", "", _row("segment", "p50 µs", "p99 µs", "chains"), _row(*["---"] * 4)]
        lines += [_row(k, v["p50"], v["p99"], v["n"]) for k, v in seg.items()]
    return lines


def _footprint(d: dict[str, Any]) -> tuple[list[str], list[tuple[str, str, bool | None]]]:
    lines = [f"{d['task']}/{d['condition']}, {len(d['episodes'])} ABA episodes first (split {d['split']}), commit "
             f"{d.get('commit') or '?'}. RSS counts shared pages in every process that maps them; PSS divides them; "
             "private is what the process alone holds.", "",
             _row("process", "RSS MiB", "PSS MiB", "private MiB", "peak RSS MiB"), _row(*["---"] * 5)]
    lines += [_row(p["instance"] if p["service"] != "controller" else "controller", p["rss_mb"], p["pss_mb"],
                   p["uss_mb"], p["peak_rss_mb"]) for p in d["processes"]]
    lines += ["", f"Total: RSS {d['total']['rss_mb']} MiB, PSS {d['total']['pss_mb']} MiB."]
    checks = [("one whole system (one matcher worker) ≤ 2.5 GiB, PSS", f"{d['one_worker_system_pss_mb']} MiB",
               d["one_worker_system_pss_mb"] <= 2560),
              ("one whole system (one matcher worker) ≤ 2.5 GiB, RSS summed", f"{d['one_worker_system_rss_mb']} MiB",
               d["one_worker_system_rss_mb"] <= 2560)]
    if d.get("extra_matcher_worker_mb") is not None:
        checks.append(("each extra matcher worker ≤ 400 MiB (its private memory)", f"{d['extra_matcher_worker_mb']} MiB",
                       d["extra_matcher_worker_mb"] <= 400))
    return lines, checks


def _policy(d: dict[str, Any]) -> tuple[list[str], list[tuple[str, str, bool | None]]]:
    per = d.get("backends") or {d.get("backend", "torch"): d}
    lines = [f"{d['checkpoint']}, {d['threads']} thread(s), batch {d['batch_size']}, {d['ddim_steps']} DDIM steps, "
             f"{d['iters']} iterations" + (
                 (f", the backends in interleaved blocks of {d['block']} chunks" if "block" in d else
                  ", the backends interleaved") + f" in one run; largest action difference from {next(iter(d['backends']))}'s "
                 f"{d['max_action_diff']:.1e}" if "backends" in d else "") + ".", "",
             _row("backend", "chunk p50 ms", "chunk p99 ms", "encode p50 ms", "denoise p50 ms"), _row(*["---"] * 5)]
    lines += [_row(b, f"{r['p50_ms']:.1f}", f"{r['p99_ms']:.1f}", f"{r['encode_p50_ms']:.1f}", f"{r['denoise_p50_ms']:.1f}")
              for b, r in per.items()]
    # what the policy service runs by default (services/policy/service.py: the first installed)
    served = next((b for b in ("openvino", "onnx") if b in per), next(iter(per)))
    p50 = per[served]["p50_ms"]
    name = Path(str(d["checkpoint"])).name if d.get("checkpoint") else "random weights"
    return lines, [(f"action chunk (encode + 8 DDIM steps) p50 ≤ 25 ms on one thread ({name}, {served})", f"{p50:.1f} ms",
                    p50 <= 25.0 if d["threads"] == 1 and d["ddim_steps"] == 8 else None)]


def _codec(d: dict[str, Any]) -> tuple[list[str], list[tuple[str, str, bool | None]]]:
    lines = [d.get("note") or d["what"], "", f"Load average (1 min) during the run: {d.get('load_avg_1m', '?')}.", "",
             _row("message", "bytes", "decode µs (median)", "decode µs (min)", "compiled decoder µs (median)",
                  "encode µs (median)"),
             _row(*["---"] * 6)]
    after = {name: c.get("after", c) for name, c in d["classes"].items()}  # older documents: before/after
    for name, a in after.items():
        lines.append(_row(name, d["classes"][name]["bytes"], a["decode_us"], a["decode_min_us"],
                          a.get("decode_compiled_us", a["decode_us"]), a["encode_us"]))
    checks = [(f"{name} decode ≤ 10 µs (median)", f"{after[name]['decode_us']} µs", after[name]["decode_us"] <= 10.0)
              for name in ("MatchReply", "OODVerdict") if name in after]
    return lines, checks


def _deploy(d: dict[str, Any]) -> tuple[list[str], list[tuple[str, str, bool | None]]]:
    lines = [f"{d['rounds']} rounds, shared memory {'on' if d['shared_memory'] else 'off'}.", "",
             _row("payload", "hub p50 / p99 ms", "zenohd p50 / p99 ms", "overhead p50 / p99 ms"), _row(*["---"] * 4)]
    for size in d["sizes_bytes"]:
        h, z, o = d["round_trip_ms"]["hub"][size], d["round_trip_ms"]["zenohd"][size], d["overhead_ms"][size]
        lines.append(_row(f"{size} ({d['sizes_bytes'][size]} B)", f"{h['p50']} / {h['p99']}", f"{z['p50']} / {z['p99']}",
                          f"{o['p50']} / {o['p99']}"))
    return lines, []


def _aba(d: dict[str, Any]) -> tuple[list[str], list[tuple[str, str, bool | None]]]:
    lines = [f"Started {d['started']}, commit {d['machine'].get('git_commit', '?')}."]
    checks = [(name, f"{t['value']} (target {t['target']})", bool(t["pass"])) for name, t in d["targets"].items()
              if isinstance(t, dict)]
    return lines, checks


def _tools(d: dict[str, Any]) -> tuple[list[str], list[tuple[str, str, bool | None]]]:
    lo, hi = d["overhead_ci95"]
    lines = [f"{d['task']}/{d['condition']} {d['method']}, {d['pairs']} pairs: median episode slowdown with `aba record` "
             f"{100 * d['overhead']:+.1f} % (95 % interval {100 * lo:+.1f} to {100 * hi:+.1f} %); recorder "
             f"{100 * d['recorder_cpu_core_mean']:.1f} % of a core, monitor {100 * d['monitor_cpu_core_mean']:.1f} %."]
    return lines, [(name, "", bool(ok)) for name, ok in d["checks"].items()]


#: (title, file name or glob, the command that makes it, its summariser)
SECTIONS: list[tuple[str, str, str, Callable[[dict[str, Any]], tuple[list[str], list[tuple[str, str, bool | None]]]]]] = [
    ("The whole loop: in one process, on the hub, through zenohd", "bench-stack*.json",
     "aba bench stack --episodes 3 --out docs/results/bench-stack.json; the same with --low-latency "
     "--out docs/results/bench-stack-low-latency.json", _stack),
    ("Memory per process", "bench-footprint.json",
     "aba bench footprint --matchers 2 --out docs/results/bench-footprint.json", _footprint),
    ("Policy inference", "bench-policy-*.json",
     "aba bench policy --ckpt checkpoints/<task> --backend all --out docs/results/bench-policy-<task>.json", _policy),
    ("Messages: encode and decode", "bench-codec.json", "python -m aba_proto.bench --out docs/results/bench-codec.json",
     _codec),
    ("The deployed router", "bench-deploy.json", "aba bench deploy --rounds 2000 --out docs/results/bench-deploy.json",
     _deploy),
    ("Detector, matcher and matcher pool", "bench-aba.json", "aba bench aba --out docs/results/bench-aba.json", _aba),
    ("Operator tools", "bench-tools.json", "aba bench record --pairs 30 --out docs/results/bench-tools.json", _tools),
]


def render(results: Path = RESULTS) -> str:
    """BENCHMARKS.md's text from the documents under ``results``."""
    out = ["# Benchmarks", "",
           "Generated by `aba bench report` from the measured documents in `docs/results/bench-*.json`; do not edit "
           "by hand. Each section names the command that made its document. Ratios are taken within one run; the "
           "machines are shared, so compare numbers within a section, not across.", ""]
    summary: list[tuple[str, str, bool | None]] = []
    body: list[str] = []
    for title, pattern, cmd, summarise in SECTIONS:
        files = sorted(results.glob(pattern))
        body += [f"## {title}", "", f"`{cmd}`", ""]
        if not files:
            body += [f"Not measured yet: no `{results / pattern}`.", ""]
            continue
        for path in files:
            doc = json.loads(path.read_text())
            lines, checks = summarise(doc)
            body += [f"From `{path}`" + (f", made by `{doc['command']}`" if doc.get("command") else "") + ".", "",
                     *lines, ""]
            if checks:
                body += [_row("check", "measured", ""), _row("---", "---", "---"),
                         *[_row(name, value, _check(ok)) for name, value, ok in checks], ""]
            summary += checks
    out += ["## Targets", "", _row("check", "measured", ""), _row("---", "---", "---"),
            *[_row(name, value, _check(ok)) for name, value, ok in summary], "", *body]
    return "\n".join(out).rstrip() + "\n"


def command(
    results: Path = typer.Option(RESULTS, help="folder of the bench-*.json documents"),
    out: Path = typer.Option(Path("BENCHMARKS.md"), help="where to write the report"),
) -> None:
    """BENCHMARKS.md from the measured benchmark documents, with issue 18's targets as checks."""
    text = render(results)
    out.write_text(text)
    typer.echo(f"wrote {out} ({text.count(chr(10))} lines) from {results}")
