"""The simulation catalogue: objects, backgrounds and conditions, read from TOML/YAML data.

The built-in catalogue is ``domain/catalog.toml`` (package data). ``load_catalog(extra)``
merges user files on top of it, in order: a user entry with a new name is added; one with an
existing name overrides the fields it gives (a ``parts`` list replaces the whole list). Every
entry is validated into a frozen dataclass; a problem raises ``CatalogError`` naming the file,
the entry and the field. Units: metres, kilograms, degrees, rgba in 0…1.
"""

from __future__ import annotations

import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from aba_domain.user_files import user_files

TASKS = ("sweep-trash", "object-in-cup")
SWEEP_CATEGORIES = ("recycling", "organic")
CUP_MODES = ("upright", "flat")
SPLITS = ("id", "ood")
#: shape → number of size values (see catalog.toml's header for their meaning)
SHAPES: dict[str, int] = {"sphere": 1, "box": 3, "ellipsoid": 3, "cylinder": 2, "capsule": 2,
                          "hexagon": 2, "octagon": 2, "cone": 2, "triangle": 2}
PART_ROLES = ("both", "visual", "collision")
TEXTURES = ("flat", "checker", "gradient")
MARKS = ("none", "edge", "cross", "random")
#: Semantic labels every scene has, in id order; object labels follow (catalogue order).
BASE_LABELS = ("background", "table", "robot", "wiper", "mug")
#: the fixture each task's scene has (its label)
FIXTURES = {"sweep-trash": "wiper", "object-in-cup": "mug"}
#: labels that are never a segment of their own (what the objects stand on and in front of)
NON_MASK_LABELS = ("background", "table")


def labels_in_view(segmentation: Mapping[str, Any] | None, table: Mapping[int, str]) -> list[str]:
    """The object labels (not :data:`BASE_LABELS`) whose ids appear in any camera of a simulator
    segmentation render (``{camera: (H, W) uint8 ids}``), named with ``table``; sorted, [] for none."""
    if not segmentation:
        return []
    ids = np.unique(np.concatenate([np.unique(np.asarray(s)) for s in segmentation.values()]))
    return sorted({n for n in (table.get(int(i), "") for i in ids) if n and n not in BASE_LABELS})


_SECTIONS = ("objects", "backgrounds", "conditions")


class CatalogError(ValueError):
    """A catalogue problem; the message names the file, the entry and the field."""


@dataclass(frozen=True)
class Part:
    """One primitive of an object, in the object's body frame."""

    shape: str
    size: tuple[float, ...]
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    euler: tuple[float, float, float] = (0.0, 0.0, 0.0)  # degrees
    rgba: tuple[float, float, float, float] = (0.5, 0.5, 0.5, 1.0)
    specular: float = 0.3
    shininess: float = 0.3
    role: str = "both"  # "both", "visual" (drawn, no contacts, no mass) or "collision" (hidden)


@dataclass(frozen=True)
class ObjectSpec:
    """A task object. ``category`` (sweep-trash) or ``mode`` (object-in-cup) is its correct
    behaviour; ``mass`` is per piece (kg); ``friction`` is MuJoCo's (slide, torsion, roll)."""

    name: str
    label: str
    task: str
    parts: tuple[Part, ...]
    mass: float
    friction: tuple[float, float, float] = (0.8, 0.01, 0.001)
    category: str | None = None
    mode: str | None = None
    pieces: int = 1
    scatter_radius: float = 0.0
    piece_rgba: tuple[tuple[float, float, float, float], ...] = ()
    solref: tuple[float, float] | None = None
    description: str = ""

    @property
    def behaviour(self) -> str:
        """The correct category (sweep-trash) or mode (object-in-cup)."""
        return self.category if self.task == "sweep-trash" else self.mode  # type: ignore[return-value]


@dataclass(frozen=True)
class BackgroundSpec:
    """The table top's look: base colour and an optional MuJoCo builtin texture."""

    name: str
    label: str
    rgba: tuple[float, float, float, float]
    texture: str | None = None
    rgb2: tuple[float, float, float] = (0.5, 0.5, 0.5)
    mark: str = "none"
    markrgb: tuple[float, float, float] = (0.0, 0.0, 0.0)
    random: float = 0.0


@dataclass(frozen=True)
class ConditionSpec:
    """An evaluation condition: a task with one object on one background, ID or OOD."""

    name: str
    task: str
    object: str
    background: str
    split: str
    description: str = ""


@dataclass(frozen=True)
class Catalog:
    """The merged, validated catalogue."""

    objects: Mapping[str, ObjectSpec]
    backgrounds: Mapping[str, BackgroundSpec]
    conditions: Mapping[str, ConditionSpec]
    sources: tuple[str, ...] = field(default=())

    def condition(self, name: str, task: str | None = None) -> ConditionSpec:
        """The condition called ``name`` (of ``task`` if given); else a ``CatalogError``
        listing the valid names."""
        if task is not None:
            check_task(task)
        valid = [c for c in self.conditions.values() if task is None or c.task == task]
        for cond in valid:
            if cond.name == name:
                return cond
        where = f" for task '{task}'" if task else ""
        raise CatalogError(f"unknown condition '{name}'{where}; valid: {', '.join(c.name for c in valid)}")

    def object(self, name: str) -> ObjectSpec:
        if name not in self.objects:
            raise CatalogError(f"unknown object '{name}'; valid: {', '.join(self.objects)}")
        return self.objects[name]

    def conditions_for(self, task: str) -> list[ConditionSpec]:
        check_task(task)
        return [c for c in self.conditions.values() if c.task == task]

    def id_conditions(self, task: str) -> list[ConditionSpec]:
        return [c for c in self.conditions_for(task) if c.split == "id"]

    def labels(self) -> dict[int, str]:
        """Semantic label table id → name: the base labels, then each distinct object label."""
        names = list(BASE_LABELS)
        for obj in self.objects.values():
            if obj.label not in names:
                names.append(obj.label)
        if len(names) > 255:
            raise CatalogError(f"too many semantic labels ({len(names)} > 255)")
        return dict(enumerate(names))

    def label_id(self, label: str) -> int:
        for i, name in self.labels().items():
            if name == label:
                return i
        raise CatalogError(f"unknown label '{label}'")


def check_task(task: str) -> str:
    if task not in TASKS:
        raise CatalogError(f"unknown task '{task}'; valid: {', '.join(TASKS)}")
    return task


# ----------------------------------------------------------------------------- validation
class _Ctx:
    """Where a value came from, for error messages."""

    def __init__(self, section: str, name: str, sources: Mapping[str, str]) -> None:
        self.section, self.name, self.sources = section, name, sources

    def fail(self, fld: str, msg: str) -> CatalogError:
        top = fld.split(".")[0].split("[")[0]
        src = self.sources.get(top) or self.sources.get("", "<catalogue>")
        return CatalogError(f"{src}: {self.section}.{self.name}: field '{fld}': {msg}")


def _num(ctx: _Ctx, fld: str, v: Any, lo: float | None = None, positive: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ctx.fail(fld, f"expected a number, got {v!r}")
    v = float(v)
    if positive and not v > 0:
        raise ctx.fail(fld, f"must be > 0, got {v}")
    if lo is not None and v < lo:
        raise ctx.fail(fld, f"must be >= {lo}, got {v}")
    return v


def _vec(ctx: _Ctx, fld: str, v: Any, n: int, positive: bool = False, unit: bool = False) -> tuple[float, ...]:
    if not isinstance(v, list | tuple) or len(v) != n:
        raise ctx.fail(fld, f"expected a list of {n} numbers, got {v!r}")
    out = tuple(_num(ctx, f"{fld}[{i}]", x, positive=positive) for i, x in enumerate(v))
    if unit and not all(0.0 <= x <= 1.0 for x in out):
        raise ctx.fail(fld, f"values must be in [0, 1], got {list(out)}")
    return out


def _str(ctx: _Ctx, fld: str, v: Any, choices: Iterable[str] | None = None) -> str:
    if not isinstance(v, str) or not v:
        raise ctx.fail(fld, f"expected a non-empty string, got {v!r}")
    if choices is not None and v not in (choices := tuple(choices)):
        raise ctx.fail(fld, f"'{v}' is not one of: {', '.join(choices)}")
    return v


def _known(ctx: _Ctx, raw: Mapping[str, Any], allowed: Iterable[str], prefix: str = "") -> None:
    allowed = tuple(allowed)
    for key in raw:
        if key not in allowed:
            raise ctx.fail(prefix + key, f"unknown field; valid fields: {', '.join(allowed)}")


def _required(ctx: _Ctx, raw: Mapping[str, Any], key: str, prefix: str = "") -> Any:
    if key not in raw:
        raise ctx.fail(prefix + key, "missing (required)")
    return raw[key]


def _part(ctx: _Ctx, i: int, raw: Any) -> Part:
    p = f"parts[{i}]."
    if not isinstance(raw, Mapping):
        raise ctx.fail(f"parts[{i}]", f"expected a table, got {raw!r}")
    _known(ctx, raw, ("shape", "size", "pos", "euler", "rgba", "specular", "shininess", "role"), p)
    shape = _str(ctx, p + "shape", _required(ctx, raw, "shape", p), SHAPES)
    size = _vec(ctx, p + "size", _required(ctx, raw, "size", p), SHAPES[shape], positive=True)
    return Part(
        shape=shape, size=size,
        pos=_vec(ctx, p + "pos", raw.get("pos", [0, 0, 0]), 3),  # type: ignore[arg-type]
        euler=_vec(ctx, p + "euler", raw.get("euler", [0, 0, 0]), 3),  # type: ignore[arg-type]
        rgba=_vec(ctx, p + "rgba", raw.get("rgba", [0.5, 0.5, 0.5, 1]), 4, unit=True),  # type: ignore[arg-type]
        specular=_num(ctx, p + "specular", raw.get("specular", 0.3), lo=0.0),
        shininess=_num(ctx, p + "shininess", raw.get("shininess", 0.3), lo=0.0),
        role=_str(ctx, p + "role", raw.get("role", "both"), PART_ROLES),
    )


def _object(ctx: _Ctx, raw: Mapping[str, Any]) -> ObjectSpec:
    _known(ctx, raw, ("label", "task", "category", "mode", "mass", "friction", "pieces", "scatter_radius",
                      "parts", "piece_rgba", "solref", "description"))
    task = _str(ctx, "task", _required(ctx, raw, "task"), TASKS)
    parts_raw = _required(ctx, raw, "parts")
    if not isinstance(parts_raw, list) or not parts_raw:
        raise ctx.fail("parts", "expected a non-empty list of parts")
    parts = tuple(_part(ctx, i, p) for i, p in enumerate(parts_raw))
    if all(p.role == "visual" for p in parts):
        raise ctx.fail("parts", "at least one part must collide (role 'both' or 'collision')")
    category = mode = None
    if task == "sweep-trash":
        category = _str(ctx, "category", _required(ctx, raw, "category"), SWEEP_CATEGORIES)
        if "mode" in raw:
            raise ctx.fail("mode", "sweep-trash objects declare a 'category', not a 'mode'")
    else:
        mode = _str(ctx, "mode", _required(ctx, raw, "mode"), CUP_MODES)
        if "category" in raw:
            raise ctx.fail("category", "object-in-cup objects declare a 'mode', not a 'category'")
    pieces = raw.get("pieces", 1)
    if isinstance(pieces, bool) or not isinstance(pieces, int) or not 1 <= pieces <= 30:
        raise ctx.fail("pieces", f"expected an integer in 1…30, got {pieces!r}")
    if task == "object-in-cup" and pieces != 1:
        raise ctx.fail("pieces", "object-in-cup objects are single pieces")
    piece_rgba = raw.get("piece_rgba", [])
    if not isinstance(piece_rgba, list):
        raise ctx.fail("piece_rgba", "expected a list of rgba lists")
    solref = raw.get("solref")
    return ObjectSpec(
        name=ctx.name,
        label=_str(ctx, "label", _required(ctx, raw, "label")),
        task=task,
        parts=parts,
        mass=_num(ctx, "mass", _required(ctx, raw, "mass"), positive=True),
        friction=_vec(ctx, "friction", raw.get("friction", [0.8, 0.01, 0.001]), 3, positive=True),  # type: ignore[arg-type]
        category=category, mode=mode, pieces=pieces,
        scatter_radius=_num(ctx, "scatter_radius", raw.get("scatter_radius", 0.0), lo=0.0),
        piece_rgba=tuple(_vec(ctx, f"piece_rgba[{i}]", c, 4, unit=True)  # type: ignore[misc]
                         for i, c in enumerate(piece_rgba)),
        solref=None if solref is None else _vec(ctx, "solref", solref, 2, positive=True),  # type: ignore[arg-type]
        description=str(raw.get("description", "")),
    )


def _background(ctx: _Ctx, raw: Mapping[str, Any]) -> BackgroundSpec:
    _known(ctx, raw, ("label", "rgba", "texture", "rgb2", "mark", "markrgb", "random"))
    tex = raw.get("texture")
    return BackgroundSpec(
        name=ctx.name,
        label=_str(ctx, "label", raw.get("label", ctx.name)),
        rgba=_vec(ctx, "rgba", _required(ctx, raw, "rgba"), 4, unit=True),  # type: ignore[arg-type]
        texture=None if tex is None else _str(ctx, "texture", tex, TEXTURES),
        rgb2=_vec(ctx, "rgb2", raw.get("rgb2", [0.5, 0.5, 0.5]), 3, unit=True),  # type: ignore[arg-type]
        mark=_str(ctx, "mark", raw.get("mark", "none"), MARKS),
        markrgb=_vec(ctx, "markrgb", raw.get("markrgb", [0, 0, 0]), 3, unit=True),  # type: ignore[arg-type]
        random=_num(ctx, "random", raw.get("random", 0.0), lo=0.0),
    )


def _condition(ctx: _Ctx, raw: Mapping[str, Any], objects: Mapping[str, ObjectSpec],
               backgrounds: Mapping[str, BackgroundSpec]) -> ConditionSpec:
    _known(ctx, raw, ("task", "object", "background", "split", "description"))
    task = _str(ctx, "task", _required(ctx, raw, "task"), TASKS)
    obj = _str(ctx, "object", _required(ctx, raw, "object"), objects)
    if objects[obj].task != task:
        raise ctx.fail("object", f"object '{obj}' belongs to task '{objects[obj].task}', not '{task}'")
    return ConditionSpec(
        name=ctx.name, task=task, object=obj,
        background=_str(ctx, "background", raw.get("background", "wood"), backgrounds),
        split=_str(ctx, "split", raw.get("split", "ood"), SPLITS),
        description=str(raw.get("description", "")),
    )


# ----------------------------------------------------------------------------- loading
def _read(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text()
    except OSError as exc:
        raise CatalogError(f"{path}: cannot read catalogue file: {exc}") from exc
    try:
        is_yaml = path.suffix.lower() in (".yaml", ".yml")
        data = (yaml.safe_load(text) or {}) if is_yaml else tomllib.loads(text)
    except (tomllib.TOMLDecodeError, yaml.YAMLError) as exc:
        raise CatalogError(f"{path}: not valid {path.suffix.lstrip('.').upper() or 'TOML'}: {exc}") from exc
    if not isinstance(data, dict):
        raise CatalogError(f"{path}: expected a table of sections {', '.join(_SECTIONS)}")
    for key, section in data.items():
        if key == "version":
            continue
        if key not in _SECTIONS:
            raise CatalogError(f"{path}: unknown section '{key}'; valid: {', '.join(_SECTIONS)}")
        if not isinstance(section, dict) or not all(isinstance(v, dict) for v in section.values()):
            raise CatalogError(f"{path}: section '{key}' must map names to tables")
    return data


def builtin_catalog_path() -> Path:
    return Path(str(resources.files("aba_domain").joinpath("catalog.toml")))


def load_catalog(extra: Sequence[str | Path] | None = None) -> Catalog:
    """The built-in catalogue merged with the user files in ``extra`` (TOML or YAML files, or
    folders of them: :func:`user_files`), in order."""
    paths = [builtin_catalog_path(), *user_files(extra or [])]
    raw: dict[str, dict[str, dict[str, Any]]] = {s: {} for s in _SECTIONS}
    prov: dict[str, dict[str, dict[str, str]]] = {s: {} for s in _SECTIONS}
    for path in paths:
        data = _read(path)
        for section in _SECTIONS:
            for name, entry in data.get(section, {}).items():
                raw[section].setdefault(name, {}).update(entry)
                src = prov[section].setdefault(name, {"": str(path)})
                src.update({k: str(path) for k in entry})
    objects = {n: _object(_Ctx("objects", n, prov["objects"][n]), r) for n, r in raw["objects"].items()}
    backgrounds = {n: _background(_Ctx("backgrounds", n, prov["backgrounds"][n]), r)
                   for n, r in raw["backgrounds"].items()}
    conditions = {n: _condition(_Ctx("conditions", n, prov["conditions"][n]), r, objects, backgrounds)
                  for n, r in raw["conditions"].items()}
    cat = Catalog(objects=objects, backgrounds=backgrounds, conditions=conditions,
                  sources=tuple(str(p) for p in paths))
    cat.labels()
    return cat


_DEFAULT: Catalog | None = None


def default_catalog() -> Catalog:
    """The built-in catalogue (loaded once per process)."""
    global _DEFAULT
    if _DEFAULT is None:
        _DEFAULT = load_catalog()
    return _DEFAULT


def resolve_catalog(catalog: Catalog | Path | str | list[Path] | None) -> Catalog:
    """Accept a ``Catalog``, a user file (or list of files) to merge, or ``None`` (built-in)."""
    if catalog is None:
        return default_catalog()
    if isinstance(catalog, Catalog):
        return catalog
    if isinstance(catalog, str | Path):
        return load_catalog([Path(catalog)])
    return load_catalog([Path(p) for p in catalog])
