"""Matcher benchmarks on the real datasets: per-query latency and the cv backend's mIoU, and the
harness that measures a segmentation backend against the simulator's masks.

``run_benchmark()`` — for each task with a replay buffer under ``data_dir``: build the packed
mask index (timed), then answer ``queries`` OOD queries at the **full candidate count** (λ_q off:
one candidate per trajectory, 100 / 200) and report the per-query latency p50 / p99 (ms) and the
median of each step. The queries are dataset frames matched leave-one-trajectory-out with a
four-feature correspondence (overlap + left + right edges of the object, overlap of the robot);
the candidates' plans are the dataset's next 16 actions, passed as an array, so the policy's plan
computation is excluded while K-means and the entropy are included. Backends: ``sim`` (the
query's simulator segmentation) and ``cv`` (the query segmented from RGB, LUTs warmed first).

``segmentation_report()`` — the cv backend's IoU against the simulator's masks on dataset frames
(ID) and, with ``ood=True``, on freshly simulated episodes of every condition (OOD included);
prompted (the scene's labels) and open-vocabulary (all the task's labels).

``aba bench matcher [--queries N] [--frames N] [--no-ood]`` prints both as JSON.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from aba_domain.catalog import FIXTURES, default_catalog
from aba_domain.replay_buffer import ReplayBuffer
from services.matcher.index import build_index
from services.matcher.matching import Matcher, MatcherConfig
from services.matcher.segmentation import ColourSegmenter, Segmenter, SimSegmenter
from services.sim.collect import record_demo
from services.sim.env import AbaSimEnv


@dataclass
class Frames:
    """Evaluation frames of one camera set: rgb[cam] (N, H, W, 3), seg[cam] (N, H, W), the label
    table, and per frame the labels that should be present (``scene_labels``, for prompting)."""

    task: str
    rgb: dict[str, np.ndarray]
    seg: dict[str, np.ndarray]
    label_table: dict[int, str]
    scene_labels: list[tuple[str, ...]]
    condition: list[str]


def dataset_frames(path: str | Path, n: int = 64, seed: int = 0, episodes: Sequence[int] | None = None) -> Frames:
    """``n`` rows drawn uniformly (fixed seed) from a replay buffer ."""
    buf = ReplayBuffer.open(path)
    task = str(buf.attrs["task"])
    rng = np.random.default_rng(seed)
    if episodes is None:
        rows = np.sort(rng.choice(buf.n_steps, size=min(n, buf.n_steps), replace=False))
    else:
        pool = np.concatenate([np.arange(buf.episode_slice(e).start, buf.episode_slice(e).stop) for e in episodes])
        rows = np.sort(rng.choice(pool, size=min(n, len(pool)), replace=False))
    cams = list(buf.attrs.get("cameras", ["front", "wrist"]))
    rgb = {c: np.asarray(buf.data[f"img_{c}"].get_orthogonal_selection((rows,))) for c in cams}
    seg = {c: np.asarray(buf.data[f"seg_{c}"].get_orthogonal_selection((rows,))) for c in cams}
    ep_of_row = np.searchsorted(buf.episode_ends, rows, side="right")
    episodes_meta = buf.attrs.get("episodes", [])
    cat_objects = _object_labels()
    conds, scene = [], []
    for e in ep_of_row:
        meta = episodes_meta[int(e)] if int(e) < len(episodes_meta) else {}
        obj = cat_objects.get(meta.get("object", ""), "")
        conds.append(str(meta.get("condition", "")))
        scene.append(tuple(x for x in ("robot", FIXTURES[task], obj) if x))
    return Frames(task, rgb, seg, buf.labels, scene, conds)


def _object_labels() -> dict[str, str]:
    return {name: o.label for name, o in default_catalog().objects.items()}


def sim_frames(task: str, conditions: Sequence[str], frames_per_episode: int = 8, seed: int = 123,
               image_size: int = 96) -> Frames:
    """Frames of one scripted episode per condition (any condition, OOD included), evenly spaced."""
    rgb: dict[str, list[np.ndarray]] = {"front": [], "wrist": []}
    seg: dict[str, list[np.ndarray]] = {"front": [], "wrist": []}
    scene, conds, table = [], [], {}
    for cond in conditions:
        env = AbaSimEnv(task, cond, image_size=image_size)
        try:
            arrays, _ = record_demo(env, seed=seed)
            table = dict(env.labels)
            idx = np.linspace(0, len(arrays["state"]) - 1, frames_per_episode).astype(int)
            for cam in rgb:
                rgb[cam].append(arrays[f"img_{cam}"][idx])
                seg[cam].append(arrays[f"seg_{cam}"][idx])
            scene += [("robot", FIXTURES[task], env.obj.label)] * len(idx)
            conds += [cond] * len(idx)
        finally:
            env.close()
    return Frames(task, {c: np.concatenate(v) for c, v in rgb.items()}, {c: np.concatenate(v) for c, v in seg.items()},
                  table, scene, conds)


def evaluate_segmenter(segmenter: Segmenter, frames: Frames, prompted: bool = True) -> dict[str, Any]:
    """IoU of ``segmenter`` against the simulator's masks, per camera and label (intersection and
    union summed over all frames), ``miou`` per camera (mean over the labels seen), ``miou`` overall
    (mean over cameras) and ``frame_miou`` (mean over frames of the per-frame mean IoU over the
    labels present in the frame's sim masks or prediction). ``prompted``: segment each frame
    with its scene's labels (robot, fixture, object) instead of the whole vocabulary."""
    sim = SimSegmenter(frames.label_table)
    out: dict[str, Any] = {"backend": segmenter.name, "task": frames.task, "frames": 0, "prompted": prompted,
                           "cameras": {}}
    per_frame: list[float] = []
    by_cond: dict[str, list[float]] = {}
    for cam, rgbs in frames.rgb.items():
        inter: dict[str, int] = {}
        union: dict[str, int] = {}
        for i in range(len(rgbs)):
            labels = frames.scene_labels[i] if prompted else None
            pred = segmenter.segment(rgbs[i], None, labels)
            gt = sim.segment(rgbs[i], frames.seg[cam][i], frames.scene_labels[i])
            ious = []
            for lb in set(gt.labels) | set(pred.labels):
                a, b = gt.mask(lb), pred.mask(lb)
                it, un = int((a & b).sum()), int((a | b).sum())
                inter[lb] = inter.get(lb, 0) + it
                union[lb] = union.get(lb, 0) + un
                ious.append(it / un)
            if ious:
                per_frame.append(float(np.mean(ious)))
                by_cond.setdefault(frames.condition[i], []).append(float(np.mean(ious)))
        per_label = {lb: inter[lb] / union[lb] for lb in sorted(union) if union[lb]}
        out["cameras"][cam] = {"iou": per_label, "miou": float(np.mean(list(per_label.values()))) if per_label else 0.0}
        out["frames"] = len(rgbs)
    out["miou"] = float(np.mean([c["miou"] for c in out["cameras"].values()]))
    out["frame_miou"] = float(np.mean(per_frame)) if per_frame else 0.0
    out["frame_miou_by_condition"] = {k: float(np.mean(v)) for k, v in by_cond.items()}
    return out


TASK_OBJECT = {"sweep-trash": "crumpled paper", "object-in-cup": "pen"}


def _plans_from_actions(actions: np.ndarray, episode_ends: np.ndarray, horizon: int = 16):
    def plans(rows: np.ndarray) -> np.ndarray:
        ep = np.searchsorted(episode_ends, rows, side="right")
        idx = np.minimum(rows[:, None] + np.arange(horizon)[None], episode_ends[ep][:, None] - 1)
        return actions[idx]

    return plans


def benchmark_task(dataset: str | Path, queries: int = 50, seed: int = 0, backends: tuple[str, ...] = ("sim", "cv"),
                   top_m: int = 5) -> dict[str, Any]:
    buf = ReplayBuffer.open(dataset)
    task = str(buf.attrs["task"])
    t0 = time.perf_counter()
    index = build_index(dataset)
    build_s = time.perf_counter() - t0
    matcher = Matcher.from_dataset(str(dataset), index=index, config=MatcherConfig(lambda_q=None))
    if "cv" in backends:
        seg = matcher.segmenter("cv")
        if isinstance(seg, ColourSegmenter):
            seg.warm()
    actions = np.asarray(buf.data["action"][:])
    plans_of = _plans_from_actions(actions, buf.episode_ends)
    obj = TASK_OBJECT.get(task, index.labels[-1])
    text = f"match {obj} with {obj}; align left and right edges; overlap robot with robot"
    corr = matcher.parse(text)
    rng = np.random.default_rng(seed)
    rows = rng.choice(buf.n_steps, size=queries, replace=False)
    cams = index.cameras
    out: dict[str, Any] = {"task": task, "rows": len(index), "trajectories": int(buf.n_episodes),
                           "index_build_s": round(build_s, 2), "index_mb": round(index.memory_bytes / 1e6, 1),
                           "correspondence": text, "features": len(corr), "backends": {}}
    for backend in backends:
        lat, parts, n_cand = [], {}, []
        for i, q in enumerate([rows[0], *rows]):  # the first query warms caches and is not counted
            ep = int(np.searchsorted(buf.episode_ends, q, side="right"))
            images = {c: np.asarray(buf.data[f"img_{c}"][q]) for c in cams}
            segs = {c: np.asarray(buf.data[f"seg_{c}"][q]) for c in cams} if backend == "sim" else None
            proprio = np.asarray(buf.data["state"][q])
            cands = matcher.candidates(proprio, exclude=[ep])
            plans = plans_of(cands.rows)  # computed outside the timed call (stands in for the policy)
            t = time.perf_counter()
            res = matcher.match(images, segs, proprio, corr, top_m=top_m, plans_fn=plans, backend=backend,
                                exclude=[ep])
            dt = (time.perf_counter() - t) * 1e3
            if i == 0:
                continue
            lat.append(dt)
            n_cand.append(len(res.rows))
            for k, v in res.timings_ms.items():
                parts.setdefault(k, []).append(v)
        out["backends"][backend] = {
            "queries": len(lat), "candidates": int(np.median(n_cand)),
            "p50_ms": round(float(np.percentile(lat, 50)), 2), "p99_ms": round(float(np.percentile(lat, 99)), 2),
            "mean_ms": round(float(np.mean(lat)), 2),
            "step_median_ms": {k: round(float(np.median(v)), 3) for k, v in parts.items()},
        }
    return out


def run_benchmark(data_dir: str | Path = "data", queries: int = 50, seed: int = 0,
                  backends: tuple[str, ...] = ("sim", "cv")) -> dict[str, Any]:
    """Matcher latency per OOD query at the full candidate count, per task (module docstring)."""
    results: dict[str, Any] = {"cpu_count": os.cpu_count(), "tasks": {}}
    for task in ("sweep-trash", "object-in-cup"):
        path = Path(data_dir) / f"{task}.zarr"
        if path.exists():
            results["tasks"][task] = benchmark_task(path, queries, seed, backends)
    return results


def segmentation_report(data_dir: str | Path = "data", n_frames: int = 64, seed: int = 0, ood: bool = True,
                        frames_per_episode: int = 8) -> dict[str, Any]:
    """cv-vs-sim IoU per task: dataset frames (ID) and simulated frames of every condition."""
    cat = default_catalog()
    out: dict[str, Any] = {}
    for task in FIXTURES:
        seg = ColourSegmenter(task).warm()
        rep: dict[str, Any] = {}
        path = Path(data_dir) / f"{task}.zarr"
        sets = {}
        if path.exists():
            sets["dataset"] = dataset_frames(path, n=n_frames, seed=seed)
        if ood:
            sets["simulated"] = sim_frames(task, [c.name for c in cat.conditions_for(task)], frames_per_episode)
        for name, frames in sets.items():
            for prompted in (True, False):
                t = time.perf_counter()
                r = evaluate_segmenter(seg, frames, prompted)
                r["ms_per_image"] = round((time.perf_counter() - t) * 1e3 / (len(frames.rgb) * r["frames"]), 2)
                rep[f"{name}/{'prompted' if prompted else 'open'}"] = r
        out[task] = rep
    return out


def _summary(rep: dict[str, Any]) -> dict[str, Any]:
    return {t: {k: {"frames": v["frames"], "miou": round(v["miou"], 3), "frame_miou": round(v["frame_miou"], 3),
                    "per_camera": {c: {lb: round(x, 3) for lb, x in cv["iou"].items()} for c, cv in v["cameras"].items()},
                    "by_condition": {c: round(x, 3) for c, x in v["frame_miou_by_condition"].items()},
                    "ms_per_image": v["ms_per_image"]}
                for k, v in r.items()} for t, r in rep.items()}


def run(data_dir: str | Path = "data", queries: int = 50, frames: int = 64, ood: bool = True, latency: bool = True,
        segmentation: bool = True) -> dict[str, Any]:
    """Both benchmarks (``aba bench matcher``): latency per task and the segmentation summary."""
    res: dict[str, Any] = {}
    if latency:
        res["latency"] = run_benchmark(data_dir, queries)
    if segmentation:
        res["segmentation"] = _summary(segmentation_report(data_dir, frames, ood=ood))
    return res
