"""Scripted-demonstration collection into a zarr v3 replay buffer (diffusion-policy layout).

``collect(task, ...)`` runs the scripted demonstrator on the task's ID conditions in parallel
worker processes (multiprocessing *spawn*), keeps only successful demonstrations, and writes
``<out>/<task>.zarr``:

=========================  =====================  ============================================
path                       shape, dtype           meaning
=========================  =====================  ============================================
``data/img_front``         (N, H, W, 3) uint8     front camera RGB, one row per control step
``data/img_wrist``         (N, H, W, 3) uint8     wrist camera RGB
``data/seg_front``         (N, H, W) uint8        front camera semantic label ids
``data/seg_wrist``         (N, H, W) uint8        wrist camera semantic label ids
``data/state``             (N, 10) float32        proprioception (``aba_proto.spaces``)
``data/action``            (N, 10) float32        action taken from that observation
``meta/episode_ends``      (E,) int64             exclusive end row of each episode
=========================  =====================  ============================================

Root attributes: ``task``, ``image_size``, ``cameras``, ``labels`` ({"id": name}),
``control_hz``, ``seed``, ``requested`` ({condition: count}), ``failed`` ({condition: count}) and
``episodes`` (one {condition, object, mode_or_category, seed, success, subgoals, steps} per
episode, in row order).

Robustness: every attempt is written to ``<out>/<task>.parts/<condition>/<attempt>.npz`` (or a
``.fail.json`` marker) through a temporary file and an atomic rename, so an interrupted run
leaves no half-written episode; calling ``collect`` again resumes from the finished attempts.
The buffer itself is written to ``<task>.zarr.tmp`` and renamed into place. Attempt ``a`` of
condition number ``c`` uses seed ``seed + 100003 * c + a``; the buffer keeps the first ``n``
successful attempts per condition, so the result does not depend on the number of workers.
"""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import os
import shutil
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from aba_proto import spaces

from .catalog import Catalog, check_task, resolve_catalog
from .sensors import CAMERAS

log = logging.getLogger(__name__)

#: The paper's dataset sizes: successful demonstrations per ID condition.
PAPER_EPISODES: dict[str, dict[str, int]] = {
    "sweep-trash": {"paper": 50, "mms": 50},
    "object-in-cup": {"pen": 100, "marker": 100},
}
SEED_STRIDE = 100003
ARRAYS = ("img_front", "img_wrist", "seg_front", "seg_wrist", "state", "action")


@dataclass
class CollectResult:
    """What a ``collect`` call produced."""

    path: Path
    complete: bool
    episodes: dict[str, int] = field(default_factory=dict)  # successful demos per condition
    failed: dict[str, int] = field(default_factory=dict)  # failed attempts per condition
    new_attempts: int = 0


def resolve_episodes(task: str, episodes: int | dict[str, int] | None, catalog: Catalog) -> dict[str, int]:
    """Condition → number of demonstrations. ``None``: the paper's numbers; an int: that many in
    total, split evenly over the task's ID conditions; a dict: as given (names validated)."""
    check_task(task)
    if episodes is None:
        return dict(PAPER_EPISODES[task])
    if isinstance(episodes, int):
        if episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {episodes}")
        ids = [c.name for c in catalog.id_conditions(task)]
        base, extra = divmod(episodes, len(ids))
        return {name: base + (i < extra) for i, name in enumerate(ids) if base + (i < extra) > 0}
    out = {}
    for name, n in episodes.items():
        catalog.condition(name, task)
        if int(n) < 1:
            raise ValueError(f"episodes for '{name}' must be >= 1, got {n}")
        out[name] = int(n)
    return out


# ----------------------------------------------------------------------------- worker side
_ENVS: dict[tuple, Any] = {}


def _env(task: str, condition: str, image_size: int, catalog_files: tuple[str, ...]) -> Any:
    from .env import AbaSimEnv

    key = (task, condition, image_size, catalog_files)
    if key not in _ENVS:
        _ENVS[key] = AbaSimEnv(task, condition, image_size=image_size,
                               catalog=[Path(p) for p in catalog_files] or None)
    return _ENVS[key]


def record_demo(env: Any, seed: int, behaviour: str | None = None) -> tuple[dict[str, np.ndarray], dict]:
    """Run one scripted episode on ``env``; returns (arrays by ``ARRAYS`` name, episode summary)."""
    obs, _ = env.reset(seed=seed)
    demo = env.demonstrator(behaviour)
    rows: dict[str, list[np.ndarray]] = {k: [] for k in ARRAYS}
    while not demo.finished and env.sim.step_count < env.max_steps:
        action = demo.act()
        for cam in CAMERAS:
            rows[f"img_{cam}"].append(obs["images"][cam])
            rows[f"seg_{cam}"].append(obs["segmentation"][cam])
        rows["state"].append(obs["proprio"])
        rows["action"].append(action)
        obs, *_ = env.step(action)
    arrays = {k: np.stack(v) for k, v in rows.items()}
    arrays["state"] = arrays["state"].astype(np.float32)
    arrays["action"] = arrays["action"].astype(np.float32)
    return arrays, env.episode_summary()


def _atomic_write_json(path: Path, payload: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(payload))
    os.replace(tmp, path)


def _attempt(task: str, condition: str, attempt: int, seed: int, image_size: int,
             catalog_files: tuple[str, ...], folder: str) -> tuple[str, int, bool]:
    """Worker: run one attempt and store it atomically. Returns (condition, attempt, success)."""
    env = _env(task, condition, image_size, catalog_files)
    arrays, summary = record_demo(env, seed)
    folder_p = Path(folder)
    meta = {"condition": condition, "object": env.obj.name, "mode_or_category": env.obj.behaviour,
            "seed": seed, "success": bool(summary["success"]), "subgoals": summary["subgoals"],
            "steps": int(summary["steps"]), "attempt": attempt}
    if summary["success"]:
        tmp = folder_p / f"{attempt:06d}.tmp.npz"
        np.savez_compressed(tmp, meta=np.array(json.dumps(meta)), **arrays)
        os.replace(tmp, folder_p / f"{attempt:06d}.npz")
    else:
        _atomic_write_json(folder_p / f"{attempt:06d}.fail.json", meta)
    return condition, attempt, bool(summary["success"])


# ----------------------------------------------------------------------------- main side
def _scan(folder: Path) -> tuple[list[int], list[int]]:
    """(successful attempts, failed attempts) already stored in ``folder``; removes temp files."""
    for tmp in folder.glob("*.tmp*"):
        tmp.unlink()
    ok = sorted(int(p.name.split(".")[0]) for p in folder.glob("*.npz"))
    bad = sorted(int(p.name.split(".")[0]) for p in folder.glob("*.fail.json"))
    return ok, bad


def _finished(path: Path, attrs: dict) -> bool:
    if not (path / "zarr.json").exists():
        return False
    try:
        have = dict(zarr.open_group(str(path), mode="r").attrs)
    except Exception:  # unreadable: rebuild
        return False
    return all(have.get(k) == v for k, v in attrs.items())


def collect(task: str, episodes: int | dict[str, int] | None = None, out: Path = Path("data"), workers: int = 2,
            seed: int = 0, image_size: int = 96, catalog: Catalog | Path | list[Path] | None = None,
            progress: bool = True, max_new_attempts: int | None = None, keep_parts: bool = False) -> CollectResult:
    """Collect scripted demonstrations of ``task`` into ``<out>/<task>.zarr`` (see module doc).

    ``max_new_attempts`` stops after that many new attempts (the run is then incomplete and a
    later call resumes it). ``keep_parts`` keeps the per-attempt files after consolidation.
    """
    cat = resolve_catalog(catalog)
    wanted = resolve_episodes(task, episodes, cat)
    catalog_files = tuple(str(p) for p in cat.sources[1:])
    out = Path(out)
    final = out / f"{task}.zarr"
    key_attrs = {"task": task, "image_size": int(image_size), "seed": int(seed), "requested": wanted}
    if _finished(final, key_attrs):
        have = dict(zarr.open_group(str(final), mode="r").attrs)
        log.info("%s already holds the requested demonstrations", final)
        return CollectResult(final, True, dict(wanted), dict(have.get("failed", {})))
    parts = out / f"{task}.parts"
    cond_index = {c.name: i for i, c in enumerate(cat.conditions.values())}
    state: dict[str, dict[str, Any]] = {}
    for name in wanted:
        folder = parts / name
        folder.mkdir(parents=True, exist_ok=True)
        ok, bad = _scan(folder)
        state[name] = {"ok": ok, "bad": bad, "next": max(ok + bad, default=-1) + 1, "inflight": 0}

    def need(name: str) -> int:
        s = state[name]
        return wanted[name] - len(s["ok"]) - s["inflight"]

    total = sum(wanted.values())
    new_attempts = 0
    budget = max_new_attempts if max_new_attempts is not None else 10**9
    bar = _Progress(progress, task, total)
    bar.update(sum(min(len(s["ok"]), wanted[n]) for n, s in state.items()), _failed(state))
    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(max_workers=max(1, workers), mp_context=ctx) as pool:
        inflight: dict[Future, str] = {}
        while True:
            for name in wanted:
                while need(name) > 0 and len(inflight) < 2 * max(1, workers) and new_attempts + len(inflight) < budget:
                    s = state[name]
                    attempt = s["next"]
                    s["next"] += 1
                    s["inflight"] += 1
                    fut = pool.submit(_attempt, task, name, attempt, seed + SEED_STRIDE * cond_index[name] + attempt,
                                      image_size, catalog_files, str(parts / name))
                    inflight[fut] = name
            if not inflight:
                break
            done, _ = wait(list(inflight), return_when=FIRST_COMPLETED)
            for fut in done:
                name = inflight.pop(fut)
                s = state[name]
                s["inflight"] -= 1
                _, attempt, success = fut.result()
                (s["ok"] if success else s["bad"]).append(attempt)
                new_attempts += 1
                if not success:
                    log.info("demonstration %s/%d failed; trying another seed", name, attempt)
            bar.update(sum(min(len(s["ok"]), wanted[n]) for n, s in state.items()), _failed(state))
    bar.close()
    complete = all(len(state[n]["ok"]) >= wanted[n] for n in wanted)
    failed = {n: len([a for a in s["bad"] if a < _cutoff(s, wanted[n])]) for n, s in state.items()}
    result = CollectResult(final, complete, {n: min(len(s["ok"]), wanted[n]) for n, s in state.items()},
                           failed, new_attempts)
    if not complete:
        log.warning("collection of %s stopped early (%s); run it again to resume", task, result.episodes)
        return result
    _consolidate(task, cat, state, wanted, parts, final, key_attrs, failed)
    if not keep_parts:
        shutil.rmtree(parts, ignore_errors=True)
    return result


def _cutoff(s: dict, n: int) -> int:
    """Attempt index after the n-th success (failures beyond it are not part of the dataset)."""
    ok = sorted(s["ok"])
    return ok[n - 1] + 1 if len(ok) >= n else s["next"]


def _failed(state: dict) -> int:
    return sum(len(s["bad"]) for s in state.values())


def _consolidate(task: str, cat: Catalog, state: dict, wanted: dict[str, int], parts: Path, final: Path,
                 key_attrs: dict, failed: dict[str, int]) -> None:
    files = [parts / name / f"{a:06d}.npz" for name in wanted for a in sorted(state[name]["ok"])[: wanted[name]]]
    tmp = final.with_name(final.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    root = zarr.open_group(str(tmp), mode="w", zarr_format=3)
    data = root.create_group("data")
    meta_g = root.create_group("meta")
    lengths = []
    for f in files:
        with np.load(f) as z:
            lengths.append(len(z["action"]))
            if not lengths[1:]:
                shapes = {k: (z[k].shape[1:], z[k].dtype) for k in ARRAYS}
    total = int(np.sum(lengths))
    arrays: dict[str, Any] = {}
    for k, (shape, dtype) in shapes.items():
        frame = max(1, int(np.prod(shape)) * np.dtype(dtype).itemsize)
        chunk = (max(1, min(256, 2**20 // frame)), *shape)
        arrays[k] = data.create_array(k, shape=(total, *shape), dtype=dtype, chunks=chunk)
    ends: list[int] = []
    episodes: list[dict] = []
    n = 0
    for f, t in zip(files, lengths, strict=True):
        with np.load(f) as z:
            for k in ARRAYS:
                arrays[k][n:n + t] = z[k]
            meta = json.loads(str(z["meta"]))
        n += t
        ends.append(n)
        meta.pop("attempt", None)
        episodes.append(meta)
    meta_g.create_array("episode_ends", data=np.asarray(ends, dtype=np.int64))
    image_size = int(key_attrs["image_size"])
    root.attrs.update({
        **key_attrs,
        "cameras": list(CAMERAS),
        "labels": {str(k): v for k, v in cat.labels().items()},
        "control_hz": spaces.CONTROL_HZ,
        "image_shape": [image_size, image_size, 3],
        "failed": failed,
        "episodes": episodes,
    })
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    log.info("wrote %s: %d episodes, %d steps", final, len(ends), n)


class _Progress:
    """A rich progress bar (or nothing)."""

    def __init__(self, enabled: bool, task: str, total: int) -> None:
        self.enabled = enabled
        if enabled:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self.p = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                              TextColumn("failed {task.fields[failed]}"), TimeElapsedColumn())
            self.p.start()
            self.t = self.p.add_task(f"collect {task}", total=total, failed=0)

    def update(self, done: int, failed: int) -> None:
        if self.enabled:
            self.p.update(self.t, completed=done, failed=failed)

    def close(self) -> None:
        if self.enabled:
            self.p.stop()


# ----------------------------------------------------------------------------- reading
@dataclass
class ReplayBuffer:
    """A read-only view of a collected buffer: ``data[name]`` are zarr arrays (N, …)."""

    path: Path
    data: dict[str, Any]
    episode_ends: np.ndarray
    attrs: dict[str, Any]

    @property
    def n_episodes(self) -> int:
        return len(self.episode_ends)

    @property
    def n_steps(self) -> int:
        return int(self.episode_ends[-1]) if len(self.episode_ends) else 0

    @property
    def labels(self) -> dict[int, str]:
        return {int(k): v for k, v in self.attrs["labels"].items()}

    def episode_slice(self, i: int) -> slice:
        start = int(self.episode_ends[i - 1]) if i > 0 else 0
        return slice(start, int(self.episode_ends[i]))

    def episode(self, i: int) -> dict[str, np.ndarray]:
        """All arrays of episode ``i`` as numpy arrays (T, …)."""
        sl = self.episode_slice(i)
        return {k: np.asarray(v[sl]) for k, v in self.data.items()}


def load_replay_buffer(path: Path | str) -> ReplayBuffer:
    """Open a buffer written by ``collect`` (``<out>/<task>.zarr``)."""
    root = zarr.open_group(str(path), mode="r")
    data = {k: root["data"][k] for k in ARRAYS if k in root["data"]}
    return ReplayBuffer(Path(path), data, np.asarray(root["meta"]["episode_ends"][:], dtype=np.int64),
                        dict(root.attrs))
