"""Scripted-demonstration collection into a zarr v3 replay buffer (diffusion-policy layout).

``collect(task, ...)`` runs the scripted demonstrator on the task's ID conditions in parallel
worker processes (multiprocessing *spawn*), keeps only successful demonstrations, and writes
``<out>/<task>.zarr`` in the layout of :mod:`aba_domain.replay_buffer`.

Robustness: every attempt is written to ``<out>/<task>.parts/<condition>/<attempt>.npz`` (or a
``.fail.json`` marker) through a temporary file and an atomic rename, so an interrupted run
leaves no half-written episode; calling ``collect`` again resumes from the finished attempts.
The buffer itself is written to ``<task>.zarr.tmp`` and renamed into place. Attempt ``a`` of
condition number ``c`` uses seed ``seed + 100003 * c + a`` (never a rollout seed:
:mod:`aba_domain.seeds`); the buffer keeps the first ``n``
successful attempts per condition, so the result does not depend on the number of workers.
"""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import os
import shutil
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from aba_domain.catalog import Catalog, check_task, resolve_catalog
from aba_domain.replay_buffer import ARRAYS, ReplayBuffer
from aba_domain.seeds import check_demonstration_seed
from aba_proto import spaces
from aba_runtime.lifetime import die_with_parent

from .sensors import CAMERAS

log = logging.getLogger(__name__)

#: The paper's dataset sizes: successful demonstrations per ID condition.
PAPER_EPISODES: dict[str, dict[str, int]] = {
    "sweep-trash": {"paper": 50, "mms": 50},
    "object-in-cup": {"pen": 100, "marker": 100},
}
#: The default: the datasets the shipped checkpoints' ID sides are built from, twice the paper's
#: (chosen on validation rollouts: the paper's sizes gave Vanilla 90 % on mms and 68 % on pen over
#: 50 validation rollouts, these 100 % and 88 %; docs/results/validation/README.md). sweep-trash's
#: policy is trained on it too; object-in-cup's on 400 + 400, the same 200 + 200 and 400 more
#: (``--episodes 800 --extend``; docs/results/pen/README.md).
SHIPPED_EPISODES: dict[str, dict[str, int]] = {
    "sweep-trash": {"paper": 100, "mms": 100},
    "object-in-cup": {"pen": 200, "marker": 200},
}
SEED_STRIDE = 100003


@dataclass
class CollectResult:
    """What a ``collect`` call produced."""

    path: Path
    complete: bool
    episodes: dict[str, int] = field(default_factory=dict)  # successful demos per condition
    failed: dict[str, int] = field(default_factory=dict)  # failed attempts per condition
    new_attempts: int = 0


def resolve_episodes(task: str, episodes: int | dict[str, int] | None, catalog: Catalog) -> dict[str, int]:
    """Condition → number of demonstrations. ``None``: the shipped checkpoints' (:data:`SHIPPED_EPISODES`); an int: that many in
    total, split evenly over the task's ID conditions; a dict: as given (names validated)."""
    check_task(task)
    if episodes is None:
        return dict(SHIPPED_EPISODES[task])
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


def record_demo(env: Any, seed: int, behaviour: str | None = None,
                grasp: str = "centre") -> tuple[dict[str, np.ndarray], dict]:
    """Run one scripted episode on ``env``; returns (arrays by ``ARRAYS`` name, episode summary)."""
    obs, _ = env.reset(seed=seed)
    demo = env.demonstrator(behaviour, grasp)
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


def _store_part(folder: Path, attempt: int, meta: dict, arrays: dict[str, np.ndarray]) -> None:
    """A finished attempt's ``<attempt>.npz`` (its arrays and ``meta``), written through a temp file."""
    tmp = folder / f"{attempt:06d}.tmp.npz"
    np.savez_compressed(tmp, meta=np.array(json.dumps(meta)), **arrays)
    os.replace(tmp, folder / f"{attempt:06d}.npz")


def _attempt(task: str, condition: str, attempt: int, seed: int, image_size: int,
             catalog_files: tuple[str, ...], folder: str, grasp: str = "centre") -> tuple[str, int, bool]:
    """Worker: run one attempt and store it atomically. Returns (condition, attempt, success)."""
    env = _env(task, condition, image_size, catalog_files)
    arrays, summary = record_demo(env, seed, grasp=grasp)
    folder_p = Path(folder)
    meta = {"condition": condition, "object": env.obj.name, "mode_or_category": env.obj.behaviour,
            "seed": seed, "success": bool(summary["success"]), "subgoals": summary["subgoals"],
            "steps": int(summary["steps"]), "attempt": attempt}
    if summary["success"]:
        _store_part(folder_p, attempt, meta, arrays)
    else:
        _atomic_write_json(folder_p / f"{attempt:06d}.fail.json", meta)
    return condition, attempt, bool(summary["success"])


# ----------------------------------------------------------------------------- main side
def seed_parts(old: ReplayBuffer, parts: Path, cond_index: dict[str, int], key_attrs: dict) -> int:
    """Write the episodes of a finished buffer ``old`` as finished attempts under ``parts``, and
    the attempts between them as failed ones (a demonstration's seed fixes its outcome); returns
    the number of attempts written. Raises ``DatasetError`` if ``old`` was collected with another
    task, seed, image size or grasp."""
    from aba_domain.replay_buffer import DatasetError

    defaults = {"grasp": "centre"}
    for k in ("task", "seed", "image_size", "grasp"):
        had, want = old.attrs.get(k, defaults.get(k)), key_attrs.get(k, defaults.get(k))
        if had != want:
            raise DatasetError(f"{old.path}: cannot extend a buffer collected with {k}={had!r} "
                               f"(this collection: {want!r})")
    entries = old.attrs.get("episodes", [])
    if len(entries) != old.n_episodes:
        raise DatasetError(f"{old.path}: attrs 'episodes' lists {len(entries)} of {old.n_episodes} episodes")
    written, known = 0, {}
    for i, meta in enumerate(entries):
        name = meta.get("condition")
        if name not in cond_index:
            raise DatasetError(f"{old.path}: episode {i} has condition {name!r}, not one of {sorted(cond_index)}")
        attempt = int(meta["seed"]) - int(key_attrs["seed"]) - SEED_STRIDE * cond_index[name]
        if attempt < 0:
            raise DatasetError(f"{old.path}: episode {i}'s seed {meta['seed']} is not an attempt of this collection")
        folder = parts / name
        folder.mkdir(parents=True, exist_ok=True)
        known.setdefault(name, set()).add(attempt)
        if not (folder / f"{attempt:06d}.npz").exists():
            _store_part(folder, attempt, {**meta, "attempt": attempt}, old.episode(i))
            written += 1
    for name, attempts in known.items():
        for a in set(range(max(attempts))) - attempts:
            marker = parts / name / f"{a:06d}.fail.json"
            if not marker.exists() and not (parts / name / f"{a:06d}.npz").exists():
                _atomic_write_json(marker, {"condition": name, "attempt": a, "success": False,
                                            "seeded_from": str(old.path)})
                written += 1
    return written


def _scan(folder: Path) -> tuple[list[int], list[int]]:
    """(successful attempts, failed attempts) already stored in ``folder``; removes temp files."""
    for tmp in folder.glob("*.tmp*"):
        tmp.unlink()
    ok = sorted(int(p.name.split(".")[0]) for p in folder.glob("*.npz"))
    bad = sorted(int(p.name.split(".")[0]) for p in folder.glob("*.fail.json"))
    return ok, bad


def _key_attrs(task: str, image_size: int, seed: int, wanted: dict[str, int], grasp: str) -> dict:
    """The attributes that say what a buffer holds; ``grasp`` only when not the default, so that
    every earlier dataset's stay as they were. ValueError for a grasp ``task`` lacks."""
    from .scripted import check_grasp

    attrs = {"task": task, "image_size": int(image_size), "seed": int(seed), "requested": wanted}
    if check_grasp(task, grasp) != "centre":
        attrs["grasp"] = grasp
    return attrs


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
            progress: bool = True, max_new_attempts: int | None = None, keep_parts: bool = False,
            extend: Path | None = None, grasp: str = "centre") -> CollectResult:
    """Collect scripted demonstrations of ``task`` into ``<out>/<task>.zarr`` (see module doc).

    ``max_new_attempts`` stops after that many new attempts (a later call resumes). ``keep_parts``
    keeps the per-attempt files. ``extend``: a finished buffer (same task, seed, image size and
    grasp) whose episodes count as finished attempts (:func:`seed_parts`): only the extra ones are
    run. ``grasp``: the cup demonstrator's (``GRASPS`` in ``scripted``)."""
    cat = resolve_catalog(catalog)
    wanted = resolve_episodes(task, episodes, cat)
    catalog_files = tuple(str(p) for p in cat.sources[1:])
    final = Path(out) / f"{task}.zarr"
    key_attrs = _key_attrs(task, image_size, seed, wanted, grasp)
    if _finished(final, key_attrs):
        have = dict(zarr.open_group(str(final), mode="r").attrs)
        log.info("%s already holds the requested demonstrations", final)
        return CollectResult(final, True, dict(wanted), dict(have.get("failed", {})))
    parts = Path(out) / f"{task}.parts"
    cond_index = {c.name: i for i, c in enumerate(cat.conditions.values())}
    if extend is not None:
        seed_parts(ReplayBuffer.open(extend), parts, cond_index, key_attrs)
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
    # the workers die with this process (a SIGTERM or SIGKILL of `aba collect` leaves no orphans)
    with ProcessPoolExecutor(max_workers=max(1, workers), mp_context=ctx, initializer=die_with_parent,
                             initargs=(os.getpid(),)) as pool:
        inflight: dict[Future, str] = {}
        while True:
            for name in wanted:
                while need(name) > 0 and len(inflight) < 2 * max(1, workers) and new_attempts + len(inflight) < budget:
                    s = state[name]
                    attempt = s["next"]
                    s["next"] += 1
                    s["inflight"] += 1
                    attempt_seed = check_demonstration_seed(seed + SEED_STRIDE * cond_index[name] + attempt)
                    fut = pool.submit(_attempt, task, name, attempt, attempt_seed, image_size, catalog_files,
                                      str(parts / name), grasp)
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
    episodes: list[dict] = []
    for f in files:  # an .npz member is read on access: this reads the metadata only
        with np.load(f) as z:
            meta = json.loads(str(z["meta"]))
        meta.pop("attempt", None)
        episodes.append(meta)

    def arrays() -> Iterator[dict[str, np.ndarray]]:
        for f in files:
            with np.load(f) as z:
                yield {k: z[k] for k in ARRAYS}

    image_size = int(key_attrs["image_size"])
    buf = ReplayBuffer.write(final, arrays(), {
        **key_attrs,
        "cameras": list(CAMERAS),
        "labels": {str(k): v for k, v in cat.labels().items()},
        "control_hz": spaces.CONTROL_HZ,
        "image_shape": [image_size, image_size, 3],
        "failed": failed,
        "episodes": episodes,
    })
    log.info("wrote %s: %d episodes, %d steps", final, buf.n_episodes, buf.n_steps)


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
