"""``aba lab layouts``: where in the scene's layout rollouts fail.

A rollout's seed fixes its initial layout (``AbaSimEnv.reset(seed=…)``), so the layout of every
record can be recreated without rerunning it. This reads record folders, resets the sim once per
seed, and relates success to the first object piece's initial position (x, y in m, world frame)
and yaw (degrees):

    aba lab layouts runs/pen/base --task object-in-cup --condition pen --out docs/pen-layouts.png

It prints success per bin of x (the 15 cm range the object-in-cup layout draws from), and
``--out`` writes a scatter of x against yaw, failures marked.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from aba.records import RECORDS_FILE, read_records
from aba_lab.report.text import fmt_rate, md_table


@dataclass(frozen=True)
class Layout:
    """One rollout's initial layout: object centre x, y (m), yaw (deg), and its outcome."""

    seed: int
    success: bool
    x: float
    y: float
    yaw_deg: float
    folder: str
    grasp_along_mm: float | None = None
    """Where the fingers closed, along the object's long axis: the TCP's distance (mm) from the
    object's +x end (the end the upright demonstrations grasp 30 mm from); ``None`` without a
    recording or a closing."""
    grasp_across_mm: float | None = None
    """The TCP's signed distance (mm) from the object's long axis at that step."""
    grasp_z_mm: float | None = None
    """The TCP's height (mm) above the table at that step (the pads reach 4 mm below it)."""
    key: str = ""
    """The record's key (``task/condition/method/seed``)."""

    @property
    def recording(self) -> Path:
        """Where ``aba lab eval --record`` keeps this rollout's MCAP."""
        from aba.tools.episode_recording import recording_name

        return Path(self.folder) / "recordings" / recording_name(self.key)


def layouts(folders: Sequence[Path], task: str, condition: str, method: str = "vanilla") -> list[Layout]:
    """The initial layout of every (task, condition, method) record in ``folders``, by seed."""
    from services.sim.env import AbaSimEnv
    from services.sim.scene import TABLE_TOP_Z, object_aabb

    recs = [(str(f), r) for f in folders for r in read_records(Path(f) / RECORDS_FILE)
            if r["task"] == task and r["condition"] == condition and r.get("method") == method]
    if not recs:
        raise FileNotFoundError(f"no {task}/{condition}/{method} records in {[str(f) for f in folders]}")
    env = AbaSimEnv(task, condition, render_segmentation=False)
    end = float(object_aabb(env.obj)[1][0])
    out = []
    try:
        for folder, r in recs:
            env.reset(seed=int(r["seed"]))
            pos, rot = env.sim.body_pose(env.sim.scene.piece_bodies[0])
            yaw = float(np.degrees(np.arctan2(rot[1, 0], rot[0, 0])))
            row = Layout(int(r["seed"]), bool(r["success"]), float(pos[0]), float(pos[1]), yaw, folder,
                         key=str(r["key"]))
            tcp = closing_tcp(row.recording)
            if tcp is not None:
                d = tcp[:2] - pos[:2]
                axis = rot[:2, 0] / np.linalg.norm(rot[:2, 0])
                along = 1000 * (end - float(d @ axis))
                across = 1000 * float(axis[0] * d[1] - axis[1] * d[0])
                z = 1000 * (float(tcp[2]) - TABLE_TOP_Z)
                row = replace(row, grasp_along_mm=along, grasp_across_mm=across, grasp_z_mm=z)
            out.append(row)
    finally:
        env.close()
    return out


def observations(recording: Path) -> list:
    """Every :class:`Observation` of an ``aba lab eval --record`` MCAP, in order."""
    from aba.tools.recording_reader import iter_raw
    from aba_proto.codec import ProtocolError, decode
    from aba_proto.messages import Observation

    out = []
    for _, key, payload in iter_raw(recording):
        if key.endswith("/obs"):
            try:
                out.append(decode(payload, Observation))
            except ProtocolError:  # another message type on a matching key
                continue
    return out


def closing_step(obs: Sequence, closed_fraction: float = 0.5) -> int | None:
    """Index of the first observation whose gripper width is below ``closed_fraction`` of the
    first one's (the fingers half closed), or ``None``."""
    from aba_proto.spaces import PROPRIO_FIELDS

    width = PROPRIO_FIELDS["gripper_width"].start
    first = float(obs[0].proprio[width]) if obs else 0.0
    for i, o in enumerate(obs):
        if first > 0 and float(o.proprio[width]) < closed_fraction * first:
            return i
    return None


def closing_tcp(recording: Path, closed_fraction: float = 0.5) -> np.ndarray | None:
    """The TCP position (3,) (m) where the fingers are half closed (:func:`closing_step`), from an
    ``aba lab eval --record`` MCAP; ``None`` if there is no such file or step."""
    if not recording.is_file():
        return None
    obs = observations(recording)
    i = closing_step(obs, closed_fraction)
    return None if i is None else np.asarray(obs[i].proprio[:3], dtype=np.float64)


def closing_sheet(recordings: Sequence[tuple[str, Path]], path: Path, offsets: Sequence[int] = (-3, 0, 4),
                  scale: int = 2) -> Path:
    """A PNG: one row per ``(label, recording)``, the front and wrist images ``offsets`` steps
    from where the fingers are half closed, each captioned with the step and TCP height."""
    import cv2

    from aba_runtime.images import caption, upscale

    rows = []
    for label, rec in recordings:
        obs = observations(rec)
        i = closing_step(obs)
        if i is None:
            raise ValueError(f"{rec}: the fingers never close")
        tiles = []
        for off in offsets:
            o = obs[min(max(i + off, 0), len(obs) - 1)]
            for cam in sorted(o.images):
                text = f"{label} {cam} t={o.step} z={1000 * float(o.proprio[2]):.0f}mm"
                tiles.append(caption(upscale(np.asarray(o.images[cam]), scale), text, scale=0.35))
        rows.append(np.concatenate(tiles, axis=1))
    width = max(r.shape[1] for r in rows)
    sheet = np.concatenate([np.pad(r, ((0, 2), (0, width - r.shape[1]), (0, 0))) for r in rows], axis=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    return path


def bin_table(rows: Sequence[Layout], bins: int = 5) -> str:
    """Markdown: success per equal-width bin of x, per folder."""
    xs = np.array([r.x for r in rows])
    edges = np.linspace(xs.min(), xs.max() + 1e-9, bins + 1)
    folders = list(dict.fromkeys(r.folder for r in rows))
    table = []
    for i in range(bins):
        cells = [f"{100 * edges[i]:.1f}–{100 * edges[i + 1]:.1f}"]
        for f in folders:
            inside = [r for r in rows if r.folder == f and edges[i] <= r.x < edges[i + 1]]
            cells.append(fmt_rate(sum(r.success for r in inside), len(inside), True) if inside else "—")
        table.append(cells)
    return md_table(["object x (cm)", *(f"`{f}`" for f in folders)], table)


def grasp_table(rows: Sequence[Layout]) -> str:
    """Markdown: where the fingers closed (TCP height, distance along and across the object),
    median [5th–95th percentile] in mm, for successes and failures per folder; empty without
    recordings."""
    table = []
    for f in dict.fromkeys(r.folder for r in rows):
        for ok in (True, False):
            mine = [r for r in rows if r.folder == f and r.success == ok and r.grasp_z_mm is not None]
            if not mine:
                continue
            cells = [f"`{f}`", "success" if ok else "failure", str(len(mine))]
            for name in ("grasp_z_mm", "grasp_along_mm", "grasp_across_mm"):
                v = np.array([getattr(r, name) for r in mine])
                lo, mid, hi = np.percentile(v, [5, 50, 95])
                cells.append(f"{mid:.1f} [{lo:.1f}–{hi:.1f}]")
            table.append(cells)
    if not table:
        return ""
    return md_table(["folder", "rollouts", "n", "TCP height (mm)", "from the +x end (mm)", "off the axis (mm)"],
                    table)


def plot(rows: Sequence[Layout], path: Path, title: str) -> None:
    """Per folder: x (cm) against yaw (deg), successes as dots and failures as red crosses; and,
    with recordings, the TCP height where the fingers closed against x."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folders = list(dict.fromkeys(r.folder for r in rows))
    grasp = any(r.grasp_z_mm is not None for r in rows)
    fig, axes = plt.subplots(len(folders), 2 if grasp else 1, figsize=(11 if grasp else 7, 2.2 * len(folders) + 0.6),
                             sharex=True, squeeze=False)
    for row, f in zip(axes, folders, strict=True):
        mine = [r for r in rows if r.folder == f]
        ok = [r for r in mine if r.success]
        bad = [r for r in mine if not r.success]
        panels = [("yaw_deg", "yaw at reset (°)")] + ([("grasp_z_mm", "TCP height at closing (mm)")] if grasp else [])
        for ax, (field, ylabel) in zip(row, panels, strict=True):
            for group, style in ((ok, {"s": 14, "c": "tab:blue", "label": "success"}),
                                 (bad, {"s": 40, "c": "tab:red", "marker": "x", "label": "failure"})):
                pts = [(100 * r.x, getattr(r, field), r.seed) for r in group if getattr(r, field) is not None]
                ax.scatter([p[0] for p in pts], [p[1] for p in pts], **style)
                if group is bad:
                    for x, y, seed in pts:
                        ax.annotate(str(seed), (x, y), fontsize=6, xytext=(3, 3), textcoords="offset points")
            ax.set_ylabel(ylabel, fontsize=8)
            ax.set_title(f"{f}: {len(ok)}/{len(mine)}", fontsize=9)
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7, loc="upper right")
    for ax in axes[-1]:
        ax.set_xlabel("object centre x at reset (cm, world)")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
