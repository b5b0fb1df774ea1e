"""The simulation catalogue: built-in content, user files, and error messages."""

from __future__ import annotations

from pathlib import Path

import pytest

from aba_domain.catalog import BASE_LABELS, CatalogError, load_catalog

SWEEP = ["paper", "mms", "paper-bg", "mms-bg", "doritos", "napkin", "thumb-tack"]
CUP = ["pen", "marker", "pen-bg", "marker-bg", "pencil", "battery", "block"]


def test_builtin_has_the_14_conditions() -> None:
    cat = load_catalog()
    assert [c.name for c in cat.conditions_for("sweep-trash")] == SWEEP
    assert [c.name for c in cat.conditions_for("object-in-cup")] == CUP
    assert {c.name for c in cat.conditions.values() if c.split == "id"} == {"paper", "mms", "pen", "marker"}
    for name in ("paper-bg", "mms-bg", "pen-bg", "marker-bg"):
        cond = cat.conditions[name]
        assert cond.background == "black-cloth" and cond.object == name.removesuffix("-bg")


def test_declared_behaviours() -> None:
    cat = load_catalog()
    behaviour = {n: o.behaviour for n, o in cat.objects.items()}
    assert behaviour == {"paper": "recycling", "mms": "organic", "doritos": "organic", "napkin": "recycling",
                         "thumb-tack": "recycling", "pen": "upright", "marker": "flat", "pencil": "upright",
                         "battery": "flat", "block": "flat"}
    assert cat.objects["mms"].pieces >= 6
    labels = cat.labels()
    assert [labels[i] for i in range(len(BASE_LABELS))] == list(BASE_LABELS)
    assert {o.label for o in cat.objects.values()} <= set(labels.values())


def test_user_toml_adds_and_overrides(tmp_path: Path) -> None:
    f = tmp_path / "mine.toml"
    f.write_text("""
[objects.eraser]
label = "eraser"
task = "object-in-cup"
mode = "flat"
mass = 0.01
parts = [{ shape = "box", size = [0.02, 0.01, 0.006], rgba = [0.9, 0.4, 0.5, 1] }]

[objects.pen]
mass = 0.02

[conditions.eraser]
task = "object-in-cup"
object = "eraser"
""")
    cat = load_catalog([f])
    assert cat.objects["eraser"].mode == "flat"
    assert cat.objects["pen"].mass == 0.02 and cat.objects["pen"].mode == "upright"  # field-level override
    assert cat.conditions["eraser"].split == "ood" and cat.conditions["eraser"].background == "wood"
    assert "eraser" in cat.labels().values()
    assert str(f) in cat.sources


def test_user_yaml(tmp_path: Path) -> None:
    f = tmp_path / "mine.yaml"
    f.write_text("backgrounds:\n  green:\n    rgba: [0.1, 0.5, 0.1, 1.0]\n"
                 "conditions:\n  pen-green:\n    task: object-in-cup\n    object: pen\n    background: green\n")
    cat = load_catalog([f])
    assert cat.conditions["pen-green"].background == "green"


@pytest.mark.parametrize(("text", "needles"), [
    ("[objects.pen]\nmass = -1\n", ["objects.pen", "'mass'", "> 0"]),
    ("[objects.pen]\ncolour = 3\n", ["objects.pen", "'colour'", "unknown field"]),
    ("[objects.pen]\nmode = 'sideways'\n", ["objects.pen", "'mode'", "upright, flat"]),
    ("[objects.x]\nlabel='x'\ntask='sweep-trash'\ncategory='organic'\nmass=0.1\n"
     "parts=[{shape='blob', size=[1]}]\n", ["objects.x", "'parts[0].shape'", "sphere"]),
    ("[objects.x]\nlabel='x'\ntask='sweep-trash'\ncategory='organic'\nmass=0.1\n"
     "parts=[{shape='box', size=[1, 2]}]\n", ["objects.x", "'parts[0].size'", "3 numbers"]),
    ("[conditions.c]\ntask='object-in-cup'\nobject='nope'\n", ["conditions.c", "'object'", "pen, marker"]),
    ("[conditions.c]\ntask='object-in-cup'\nobject='paper'\n", ["conditions.c", "'object'", "sweep-trash"]),
    ("[conditions.c]\ntask='cooking'\nobject='pen'\n", ["conditions.c", "'task'", "sweep-trash, object-in-cup"]),
    ("[widgets.a]\nx = 1\n", ["unknown section 'widgets'"]),
])
def test_errors_name_file_entry_field(tmp_path: Path, text: str, needles: list[str]) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(CatalogError) as err:
        load_catalog([f])
    msg = str(err.value)
    assert str(f) in msg
    for needle in needles:
        assert needle in msg, msg


def test_invalid_toml_and_missing_file(tmp_path: Path) -> None:
    f = tmp_path / "broken.toml"
    f.write_text("[objects.pen\n")
    with pytest.raises(CatalogError, match=r"broken\.toml"):
        load_catalog([f])
    with pytest.raises(CatalogError, match="cannot read"):
        load_catalog([tmp_path / "missing.toml"])


def test_unknown_names_list_valid_ones() -> None:
    cat = load_catalog()
    with pytest.raises(CatalogError, match="valid: paper, mms, paper-bg"):
        cat.condition("banana", "sweep-trash")
    with pytest.raises(CatalogError, match="valid: sweep-trash, object-in-cup"):
        cat.conditions_for("juggling")
    with pytest.raises(CatalogError, match="valid: paper"):
        cat.object("banana")
