"""The layers import only downward: wire (``aba_proto``) → runtime (``aba.runtime``) → shared
domain and data (``aba.domain``) → services (``services.<name>``, never another service) and,
beside them, the operator tools (``aba.tools``, which import no service) → application (``aba.app``). Every import counts, also one placed inside a function."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
#: layer rank of each package prefix; a module may import its own layer and the ones below
LAYERS = {"aba_proto": 0, "aba.runtime": 1, "aba.domain": 2, "services": 3, "aba.tools": 3, "aba.app": 4}
SOURCE_DIRS = {"proto": "aba_proto", "aba": "aba", "services": "services"}


def module_name(path: Path, root: Path = ROOT) -> str:
    rel = path.relative_to(root).with_suffix("")
    parts = list(rel.parts)
    parts[0] = SOURCE_DIRS[parts[0]]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def layer_of(module: str) -> tuple[int, str] | None:
    """(rank, unit) of a project module; unit is the service for ``services.<name>``."""
    if module == "aba":
        return (0, "aba")  # the package root holds only the version
    for prefix, rank in sorted(LAYERS.items(), key=lambda kv: -len(kv[0])):
        if module == prefix or module.startswith(prefix + "."):
            unit = ".".join(module.split(".")[:2]) if prefix == "services" else prefix
            return rank, unit
    return None


def imports_of(path: Path, module: str) -> list[tuple[int, str]]:
    """(line, absolute module) of every import in the file, nested ones included."""
    tree = ast.parse(path.read_text(), str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            out.append((node.lineno, target))
            # ``from pkg import mod`` imports the module ``pkg.mod`` too
            out += [(node.lineno, f"{target}.{a.name}") for a in node.names if layer_of(f"{target}.{a.name}")]
    return out


def violations(root: Path = ROOT) -> list[str]:
    found = []
    for src_dir in SOURCE_DIRS:
        for path in sorted((root / src_dir).rglob("*.py")):
            module = module_name(path, root)
            own = layer_of(module)
            if own is None:
                continue
            seen_lines: set[int] = set()
            for line, target in imports_of(path, module):
                other = layer_of(target)
                if line in seen_lines:
                    continue
                if other is None or module == "aba" or target == "aba":
                    continue
                where = f"{path.relative_to(root)}:{line}: {module} imports {target}"
                if other[0] > own[0]:
                    found.append(f"{where} (a higher layer)")
                    seen_lines.add(line)
                elif other[0] == own[0] == LAYERS["services"] and other[1] != own[1] and other[1] != "services":
                    found.append(f"{where} (another service)")
                    seen_lines.add(line)
    return found


def test_every_module_belongs_to_a_layer() -> None:
    strays = [module_name(p) for d in SOURCE_DIRS for p in (ROOT / d).rglob("*.py")
              if layer_of(module_name(p)) is None]
    assert not strays, f"modules outside every layer: {strays}"


def test_imports_only_go_down() -> None:
    assert not violations(), "\n".join(violations())


@pytest.mark.parametrize(("module", "planted", "why"), [
    ("services/matcher/planted.py", "from services.sim.env import AbaSimEnv\n", "another service"),
    ("aba/domain/planted.py", "def f():\n    from services.policy import model\n", "a higher layer"),
    ("aba/runtime/planted.py", "from aba.app import rollout\n", "a higher layer"),
    ("proto/planted.py", "import aba.runtime.transport\n", "a higher layer"),
])
def test_a_planted_violation_is_found(tmp_path: Path, module: str, planted: str, why: str) -> None:
    tree = tmp_path / "tree"
    for d in SOURCE_DIRS:
        (tree / d).mkdir(parents=True)
    target = tree / module
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text(planted)
    (tree / "services" / "sim").mkdir(exist_ok=True)
    (tree / "services" / "sim" / "env.py").write_text("class AbaSimEnv: ...\n")
    found = violations(tree)
    assert len(found) == 1 and why in found[0], found
