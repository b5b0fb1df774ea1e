"""``aba lab report benchmarks``: ``BENCHMARKS.md`` generated from the measured benchmark documents in
``docs/results/bench-*.json``, each with what it measured, where and with which command, and
the targets as checks. Nothing is typed by hand: a number in the report is one from a
file, and a file that is missing is said to be missing.

Targets: the distributed loop's control rate ≥ 0.95 × the in-process twin's (nominal and OOD),
and a whole chunk's transport ≤ 10 % of its in-process time at p99; action chunk (encode + 8 DDIM
steps) p50 ≤ 25 ms on one thread; nominal control ≥ 30 Hz including rendering; one whole system ≤
2.0 GiB, the policy process ≤ 600 MiB; each extra matcher worker ≤ 400 MiB; the one decoder within
2× of the fast path it replaced; the slim and sim images ≤ 1 GB, the policy's ≤ 2 GB, each built in ≤ 5 min.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

RESULTS = Path("docs/results")


def _check(ok: bool | None) -> str:
    return "–" if ok is None else ("✓" if ok else "✗")


def _row(*cells: object) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"


def _stack(d: dict[str, Any]) -> tuple[list[str], list[tuple[str, str, bool | None]]]:
    lines = [f"Machine: {d['machine']['cpus']} CPUs, load average {d['machine']['loadavg_start'][0]:.2f} at the start "
             f"and {d['machine']['loadavg_end'][0]:.2f} at the end; split: {d['split']}; "
             f"{len(d['plan'])} episodes per mode, interleaved.", "",
             _row("mode", "nominal Hz", "OOD Hz", "nominal chunk ms p50 / p99", "OOD chunk ms p50 / p99",
                  "OOD chunk p50 ms: encode / detect / match / act / sim"),
             _row(*["---"] * 6)]
    for mode, m in d["modes"].items():
        if "skipped" in m:
            lines.append(_row(mode, m["skipped"], "", "", "", ""))
            continue
        st = m["stages"]
        nom, ood = st.get("nominal", {}), st.get("ood", {})

        def chunk(s: dict) -> str:
            return f"{s['per_chunk_ms']['total']['p50']:.1f} / {s['per_chunk_ms']['total']['p99']:.1f}" if s else "–"

        stages = " / ".join(f"{ood['per_chunk_ms'].get(k, {}).get('p50', 0):.1f}"
                            for k in ("encode", "detect", "match", "act", "sim")) if ood else "–"
        lines.append(_row(mode, nom.get("control_hz", "–"), ood.get("control_hz", "–"), chunk(nom), chunk(ood), stages))
    lines += ["", "Against the in-process twin: the control rate's ratio, and, chunk by chunk where the modes ran "
              "the same chunks, the transport measured in the loop (each call's round trip minus the service's own "
              "time, which every reply and observation carries) as a share of the same chunk's in-process time:", "",
              _row("mode", "rate ratio nominal / OOD", "paired", "transport share p50 / p99",
                   "transport per chunk ms p50 / p99", "per call p50 ms: encode / detect / match / act / sim"),
              _row(*["---"] * 6)]
    checks = []
    how = ", CPUs held out of deep idle (--low-latency)" if d.get("low_latency") else ""
    for mode, t in d.get("transport", {}).items():
        rate, share, m = t.get("control_rate_ratio", {}), t.get("transport_share", {}), t.get("measured", {})
        per_call = m.get("per_call_ms", {})
        lines.append(_row(mode, " / ".join(str(rate.get(k, "–")) for k in ("nominal", "ood")),
                          "yes" if t.get("paired") else "no",
                          f"{share['p50']} / {share['p99']}" if share else "–",
                          f"{m['per_chunk_ms']['p50']} / {m['per_chunk_ms']['p99']}" if "per_chunk_ms" in m else "–",
                          " / ".join(str(per_call.get(k, {}).get("p50", "–")) for k in ("encode", "detect", "match",
                                                                                          "act", "sim"))))
        goal = t["targets"]
        r, s = goal["control_rate_ratio"], goal["transport_share_p99"]
        checks += [(f"control rate ≥ {r['min']} × the in-process twin's, nominal and OOD ({mode}{how})",
                    "not measured" if r["value"] is None else f"{r['value']} (the lower)", r["met"]),
                   (f"transport per whole chunk ≤ {100 * s['max']:.0f} % of its in-process time at p99 ({mode}{how})",
                    "not measured" if s["value"] is None else f"{100 * s['value']:.1f} %", s["met"])]
    lines += ["", "CPU seconds per control step and peak RSS (MiB) per process:", "",
              _row("mode", "CPU s / step", "peak RSS MiB"), _row("---", "---", "---")]
    for mode, m in d["modes"].items():
        if "skipped" not in m:
            lines.append(_row(mode, ", ".join(f"{k} {v:.4f}" for k, v in m["cpu_s_per_step"].items()),
                              ", ".join(f"{k} {v:.0f}" for k, v in m["peak_rss_mb"].items())))
    nominal_hz = d["modes"].get("hub", {}).get("stages", {}).get("nominal", {}).get("control_hz")
    checks += [(f"nominal control ≥ 30 Hz including rendering (embedded hub{how})",
               f"{nominal_hz} Hz" if nominal_hz is not None else "not measured",
               None if nominal_hz is None else nominal_hz >= 30.0)]
    return lines, checks


def _footprint(d: dict[str, Any]) -> tuple[list[str], list[tuple[str, str, bool | None]]]:
    lines = [f"{d['task']}/{d['condition']}, {len(d['episodes'])} ABA episodes first (split {d['split']}), commit "
             f"{d.get('commit') or '?'}. RSS counts shared pages in every process that maps them; PSS divides them; "
             "private is what the process alone holds.", "",
             _row("process", "RSS MiB", "PSS MiB", "private MiB", "peak RSS MiB"), _row(*["---"] * 5)]
    lines += [_row(p["instance"] if p["service"] != "controller" else "controller", p["rss_mb"], p["pss_mb"],
                   p["uss_mb"], p["peak_rss_mb"]) for p in d["processes"]]
    lines += ["", f"Total: RSS {d['total']['rss_mb']} MiB, PSS {d['total']['pss_mb']} MiB."]
    policy = max(p["rss_mb"] for p in d["processes"] if p["service"] == "policy")
    checks = [("one whole system (one matcher worker) ≤ 2.0 GiB, PSS", f"{d['one_worker_system_pss_mb']} MiB",
               d["one_worker_system_pss_mb"] <= 2048),
              ("one whole system (one matcher worker) ≤ 2.0 GiB, RSS summed", f"{d['one_worker_system_rss_mb']} MiB",
               d["one_worker_system_rss_mb"] <= 2048),
              ("the policy process ≤ 600 MiB, RSS", f"{policy} MiB", policy <= 600)]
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
             _row("message", "bytes", "decode µs (median)", "decode µs (min)", "encode µs (median)"),
             _row(*["---"] * 5)]
    after = d["classes"]
    for name, a in after.items():
        lines.append(_row(name, a["bytes"], a["decode_us"], a["decode_min_us"], a["encode_us"]))
    return lines, []


#: the one decoder's decode time over the fast path it replaced, at most
MAX_DECODE_RATIO = 2.0


def _codec_change(d: dict[str, Any]) -> tuple[list[str], list[tuple[str, str, bool | None]]]:
    names = list(d["pairs"][0]["one_decoder"]["classes"])
    ratios = {n: sorted(p["one_decoder"]["classes"][n]["decode_us"] / p["fast_path"]["classes"][n]["decode_us"]
                        for p in d["pairs"]) for n in names}
    lines = [d["what"] + ".", "", _row("message", *[f"pair {i + 1}: one decoder / fast path µs"
                                                  for i in range(len(d["pairs"]))], "ratio (median)"),
             _row(*["---"] * (len(d["pairs"]) + 2))]
    for n in names:
        cells = [f"{p['one_decoder']['classes'][n]['decode_us']} / {p['fast_path']['classes'][n]['decode_us']}"
                 for p in d["pairs"]]
        lines.append(_row(n, *cells, f"{ratios[n][len(ratios[n]) // 2]:.2f}"))
    checks = [(f"{n} decode ≤ {MAX_DECODE_RATIO:g} × the retired fast path's (median of the pairs)",
               f"{ratios[n][len(ratios[n]) // 2]:.2f} ×", ratios[n][len(ratios[n]) // 2] <= MAX_DECODE_RATIO)
              for n in names]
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


def _images(d: dict[str, Any]) -> tuple[list[str], list[tuple[str, str, bool | None]]]:
    lines = [f"Built by {d['engine']} at commit {d.get('commit') or '?'}; sizes uncompressed as the engine reports "
             "them (GB = 10⁹ bytes); build time 0: made before, not rebuilt in that run.", "",
             _row("image", "extras", "size GB", "build s"), _row(*["---"] * 4)]
    size = {i["tag"]: i["bytes"] / 1e9 for i in d["images"]}
    lines += [_row(i["tag"], " ".join(i["extras"]) or "—", f"{i['bytes'] / 1e9:.2f}", i["build_s"]) for i in d["images"]]
    builds = {i["tag"]: i["build_s"] for i in d["images"] if i["extras"]}
    checks = [(f"{tag.split(':')[1]} image ≤ {limit:g} GB, no torch", f"{size[tag]:.2f} GB", size[tag] <= limit)
              for tag, limit in (("localhost/aba:slim", 1), ("localhost/aba:sim", 1), ("localhost/aba:policy", 2))
              if tag in size]
    checks.append(("each service image built in ≤ 5 min", f"{max(builds.values())} s at most",
                   max(builds.values()) <= 300 if builds else None))
    return lines, checks


#: (title, file name or glob, the command that makes it, its summariser)
SECTIONS: list[tuple[str, str, str, Callable[[dict[str, Any]], tuple[list[str], list[tuple[str, str, bool | None]]]]]] = [
    ("The whole loop: in one process, on the hub, through zenohd", "bench-stack*.json",
     "aba bench stack --episodes 3 --out docs/results/bench-stack.json; the same with --low-latency "
     "--out docs/results/bench-stack-low-latency.json", _stack),
    ("Container images", "bench-images.json", "deploy/images.sh --report docs/results/bench-images.json", _images),
    ("Memory per process", "bench-footprint.json",
     "aba bench footprint --matchers 2 --out docs/results/bench-footprint.json", _footprint),
    ("Policy inference", "bench-policy-*.json",
     "aba bench policy --ckpt checkpoints/<task> --backend all --out docs/results/bench-policy-<task>.json", _policy),
    ("Messages: encode and decode", "bench-codec.json", "aba bench codec --out docs/results/bench-codec.json",
     _codec),
    ("The one decoder against the fast path it replaced", "bench-codec-change.json",
     "python -m aba_proto.bench at git 18f21d4 and aba bench codec, alternating (one-off)", _codec_change),
    ("The deployed router", "bench-deploy.json", "aba bench deploy --rounds 2000 --out docs/results/bench-deploy.json",
     _deploy),
    ("Detector, matcher and matcher pool", "bench-aba.json", "aba bench aba --out docs/results/bench-aba.json", _aba),
    ("Operator tools", "bench-tools.json", "aba bench tools --pairs 30 --out docs/results/bench-tools.json", _tools),
]


def render(results: Path = RESULTS) -> str:
    """BENCHMARKS.md's text from the documents under ``results``."""
    out = ["# Benchmarks", "",
           "Generated by `aba lab report benchmarks` from the measured documents in `docs/results/bench-*.json`; do not edit "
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
