"""CLI commands of the simulation (plain typer-annotated functions; ``aba.cli.main`` registers them).

* ``collect``: scripted demonstrations → ``<out>/<task>.zarr`` (see ``services.sim.collect``)
* ``render``: one PNG of a condition's first observation: both cameras, RGB and segmentation
* ``demo_video``: a GIF of the scripted demonstration of a condition
* ``contact_sheet``: all conditions' front views in one PNG (``docs/conditions.png``)

Unknown task / condition names raise ``typer.BadParameter`` (exit status 2) listing valid names.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from aba_domain.catalog import Catalog, CatalogError, check_task, resolve_catalog
from aba_domain.replay_buffer import DatasetError
from aba_runtime.images import caption

log = logging.getLogger(__name__)

TaskArg = Annotated[str, typer.Option("--task", help="task: sweep-trash or object-in-cup")]
ConditionArg = Annotated[str, typer.Option("--condition", help="condition name, e.g. paper, mms, pen, marker, pen-bg, pencil")]
CatalogOpt = Annotated[list[Path] | None, typer.Option("--catalog", help="extra catalogue file (TOML/YAML), repeatable")]
SeedOpt = Annotated[int, typer.Option(help="episode seed")]


def _catalog(files: list[Path] | None) -> Catalog:
    try:
        return resolve_catalog(list(files) if files else None)
    except CatalogError as exc:
        raise typer.BadParameter(str(exc), param_hint="--catalog") from None


def _check(task: str, condition: str | None, files: list[Path] | None) -> Catalog:
    cat = _catalog(files)
    try:
        check_task(task)
    except CatalogError as exc:
        raise typer.BadParameter(str(exc), param_hint="TASK") from None
    if condition is not None:
        try:
            cat.condition(condition, task)
        except CatalogError as exc:
            raise typer.BadParameter(str(exc), param_hint="CONDITION") from None
    return cat


def label_colours(n: int = 256) -> np.ndarray:
    """(n, 3) uint8 colour per label id: fixed colours for the base labels, then golden-ratio hues."""
    import colorsys

    cols = np.zeros((n, 3), np.uint8)
    for i in range(n):
        r, g, b = colorsys.hsv_to_rgb((0.13 + i * 0.618034) % 1.0, 0.85, 0.95)
        cols[i] = (int(255 * r), int(255 * g), int(255 * b))
    fixed = [(0, 0, 0), (150, 120, 90), (200, 200, 200), (40, 90, 220), (30, 170, 170)]
    cols[: len(fixed)] = fixed
    return cols


def colourise(seg: np.ndarray) -> np.ndarray:
    """(H, W) label ids → (H, W, 3) uint8 colours."""
    return label_colours()[seg]


def _legend(labels: dict[int, str], present: set[int], width: int, scale: float = 0.4) -> np.ndarray:
    import cv2

    items = [(i, labels[i]) for i in sorted(present) if i in labels]
    row_h = max(14, int(30 * scale))
    img = np.full((row_h * ((len(items) + 1) // 2) + 6, width, 3), 255, np.uint8)
    cols = label_colours()
    for k, (i, name) in enumerate(items):
        x, y = (k % 2) * (width // 2) + 4, (k // 2) * row_h + 4
        cv2.rectangle(img, (x, y), (x + row_h - 4, y + row_h - 4), tuple(int(c) for c in cols[i]), -1)
        cv2.putText(img, f"{i}: {name}", (x + row_h + 2, y + row_h - 5), cv2.FONT_HERSHEY_SIMPLEX, scale,
                    (0, 0, 0), 1, cv2.LINE_AA)
    return img


def render(task: TaskArg, condition: ConditionArg,
           out: Annotated[Path, typer.Option(help="PNG file to write")] = Path("render.png"),
           seed: SeedOpt = 0,
           size: Annotated[int, typer.Option(help="image size in pixels (square, per camera)")] = 256,
           catalog: CatalogOpt = None) -> None:
    """Render a condition's first observation: front and wrist RGB (top), segmentation (bottom)."""
    import imageio.v2 as imageio

    from .env import AbaSimEnv

    cat = _check(task, condition, catalog)
    env = AbaSimEnv(task, condition, image_size=size, catalog=cat)
    obs, _ = env.reset(seed=seed)
    env.close()
    top = np.concatenate([caption(obs["images"][c], f"{condition}: {c}") for c in ("front", "wrist")], axis=1)
    bottom = np.concatenate([colourise(obs["segmentation"][c]) for c in ("front", "wrist")], axis=1)
    present = set(np.unique(np.concatenate([obs["segmentation"][c].ravel() for c in ("front", "wrist")])).tolist())
    sheet = np.concatenate([top, bottom, _legend(env.labels, present, top.shape[1])], axis=0)
    out.parent.mkdir(parents=True, exist_ok=True)
    imageio.imwrite(out, sheet)
    typer.echo(f"wrote {out} ({sheet.shape[1]}×{sheet.shape[0]})")


def demo_video(task: TaskArg, condition: ConditionArg,
               out: Annotated[Path, typer.Option(help="GIF file to write")] = Path("demo.gif"),
               seed: SeedOpt = 0,
               size: Annotated[int, typer.Option(help="image size in pixels (square, per camera)")] = 128,
               every: Annotated[int, typer.Option(help="keep every n-th control step")] = 2,
               catalog: CatalogOpt = None) -> None:
    """A GIF of the scripted demonstration (front | wrist), with the sub-goal status."""
    import imageio.v2 as imageio

    from .env import AbaSimEnv

    cat = _check(task, condition, catalog)
    env = AbaSimEnv(task, condition, image_size=size, catalog=cat, render_segmentation=False)
    obs, info = env.reset(seed=seed)
    demo = env.demonstrator()
    frames = []

    def frame(o: dict, inf: dict) -> np.ndarray:
        status = " ".join(f"{k}:{'Y' if v else '-'}" for k, v in inf["subgoals"].items())
        img = np.concatenate([o["images"]["front"], o["images"]["wrist"]], axis=1)
        return caption(img, f"{condition} t={o['step']} {status}", scale=0.33)

    frames.append(frame(obs, info))
    while not demo.finished and env.sim.step_count < env.max_steps:
        obs, _, _, _, info = env.step(demo.act())
        if env.sim.step_count % every == 0:
            frames.append(frame(obs, info))
    frames += [frames[-1]] * 5
    summary = env.episode_summary()
    env.close()
    out.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(out, frames, duration=every / 10.0, loop=0)
    typer.echo(f"wrote {out} ({len(frames)} frames, success={summary['success']}, {summary['subgoals']})")


def contact_sheet(out: Annotated[Path, typer.Option(help="PNG file to write")] = Path("docs/conditions.png"),
                  size: Annotated[int, typer.Option(help="tile size in pixels")] = 160,
                  seed: SeedOpt = 0, catalog: CatalogOpt = None) -> None:
    """All conditions' front-camera views in one PNG, one row per task."""
    import imageio.v2 as imageio

    from .env import AbaSimEnv

    cat = _catalog(catalog)
    rows = []
    for task in ("sweep-trash", "object-in-cup"):
        tiles = []
        for cond in cat.conditions_for(task):
            env = AbaSimEnv(task, cond.name, image_size=size, catalog=cat, render_segmentation=False)
            obs, _ = env.reset(seed=seed)
            env.close()
            tiles.append(caption(obs["images"]["front"], f"{cond.name} ({cond.split})"))
        rows.append(tiles)
    width = max(len(r) for r in rows)
    blank = np.zeros((size, size, 3), np.uint8)
    sheet = np.concatenate([np.concatenate(r + [blank] * (width - len(r)), axis=1) for r in rows], axis=0)
    out.parent.mkdir(parents=True, exist_ok=True)
    imageio.imwrite(out, sheet)
    typer.echo(f"wrote {out} ({sheet.shape[1]}×{sheet.shape[0]})")


def collect(task: TaskArg,
            episodes: Annotated[int | None, typer.Option(help="total demonstrations, split over the ID conditions "
                                                             "(default: the shipped checkpoints' 100+100 / 200+200, twice the paper's)")] = None,
            out: Annotated[Path, typer.Option(help="output folder; writes <out>/<task>.zarr")] = Path("data"),
            workers: Annotated[int, typer.Option(help="worker processes")] = 2,
            seed: Annotated[int, typer.Option(help="base seed")] = 0,
            catalog: CatalogOpt = None,
            extend: Annotated[Path | None, typer.Option(help="a finished <task>.zarr of the same --seed whose "
                                                        "episodes are kept: only the extra ones are collected")] = None,
            grasp: Annotated[str, typer.Option(help="object-in-cup: where the pads close, 'centre' (on the object's "
                                                   "axis: its own height) or 'low' (as low as the table allows: one "
                                                   "height for every object)")] = "centre",
            ) -> None:
    """Collect scripted demonstrations into a zarr replay buffer (resumable)."""
    from .collect import collect as run_collect
    from .scripted import check_grasp

    cat = _check(task, None, catalog)
    if episodes is not None and episodes < 1:
        raise typer.BadParameter("must be >= 1", param_hint="--episodes")
    if extend is not None and not (extend / "zarr.json").is_file():
        raise typer.BadParameter(f"{extend} is not a zarr replay buffer", param_hint="--extend")
    try:
        check_grasp(task, grasp)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--grasp") from None
    try:
        res = run_collect(task, episodes, out=out, workers=workers, seed=seed, catalog=cat, extend=extend,
                          grasp=grasp)
    except DatasetError as exc:
        raise typer.BadParameter(str(exc), param_hint="--extend") from None
    typer.echo(f"wrote {res.path}: {res.episodes} successful demonstrations, {res.failed} failed attempts")
