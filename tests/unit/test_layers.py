"""The layers are the top-level folders, and each imports only the ones below it:

    proto/ (aba_proto) → runtime/ (aba_runtime) → domain/ (aba_domain) → services/ (each service
    alone: never another) → aba/ (the application: the loop, the system, the tools, the CLI)
    → lab/ (aba_lab: evaluation, reports, benchmarks, chaos)

The product (every layer but the lab) never imports the lab, nor names it for a dynamic import:
``aba`` finds the lab's commands through entry points. Every import counts, also one placed
inside a function; and no modules import each other in a circle."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

from ..conftest import ROOT

#: top-level folder → (package name, layer rank), bottom first
FOLDERS = {"proto": ("aba_proto", 0), "runtime": ("aba_runtime", 1), "domain": ("aba_domain", 2),
           "services": ("services", 3), "aba": ("aba", 4), "lab": ("aba_lab", 5)}
RANK = {pkg: rank for pkg, rank in FOLDERS.values()}
LAB = "aba_lab"
#: the lab named in product code: an import of it, or a string naming it (importlib, entry points)
NAMES_THE_LAB = re.compile(r"\baba_lab\b")


def module_name(path: Path, root: Path = ROOT) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    parts[0] = FOLDERS[parts[0]][0]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def layer_of(module: str) -> tuple[int, str] | None:
    """(rank, unit) of a project module; unit is the service for ``services.<name>``."""
    top = module.split(".")[0]
    if top not in RANK:
        return None
    unit = ".".join(module.split(".")[:2]) if top == "services" else top
    return RANK[top], unit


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
            out += [(node.lineno, f"{target}.{a.name}") for a in node.names]
    return out


def sources(root: Path = ROOT) -> list[Path]:
    return sorted(p for folder in FOLDERS for p in (root / folder).rglob("*.py"))


def violations(root: Path = ROOT) -> list[str]:
    found = []
    for path in sources(root):
        module = module_name(path, root)
        own = layer_of(module)
        assert own is not None
        seen: set[int] = set()
        for line, target in imports_of(path, module):
            other = layer_of(target)
            if other is None or line in seen:
                continue
            where = f"{path.relative_to(root)}:{line}: {module} imports {target}"
            if other[0] > own[0]:
                found.append(f"{where} ({'the lab' if other[1] == LAB else 'a higher layer'})")
                seen.add(line)
            elif other[0] == own[0] == RANK["services"] and other[1] != own[1] and other[1] != "services":
                found.append(f"{where} (another service)")
                seen.add(line)
        if own[1] != LAB:
            for n, text in enumerate(path.read_text().splitlines(), 1):
                code = text.split("#", 1)[0]
                if NAMES_THE_LAB.search(code) and n not in seen:
                    found.append(f"{path.relative_to(root)}:{n}: {module} names the lab")
    return found


def module_graph(root: Path = ROOT) -> dict[str, set[str]]:
    """Project module → the project modules it imports (a package import is its ``__init__``)."""
    paths = {module_name(p, root): p for p in sources(root)}
    graph: dict[str, set[str]] = {}
    for module, path in paths.items():
        graph[module] = {t for _, t in imports_of(path, module) if t in paths and t != module}
    return graph


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:  # recursion depth is bounded by the project's module count
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


MAX_MODULE_LINES, MAX_FUNCTION_LINES = 400, 80


def too_long(root: Path = ROOT) -> list[str]:
    """Modules over :data:`MAX_MODULE_LINES` lines and functions over :data:`MAX_FUNCTION_LINES`."""
    out = []
    for path in sources(root):
        text = path.read_text()
        if text.count("\n") > MAX_MODULE_LINES:
            out.append(f"{path.relative_to(root)}: {text.count(chr(10))} lines")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                n = (node.end_lineno or node.lineno) - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    out.append(f"{path.relative_to(root)}:{node.lineno}: {node.name} is {n} lines")
    return out


def test_modules_and_functions_stay_short() -> None:
    assert too_long() == []


def test_a_long_module_and_a_long_function_are_found(tmp_path: Path) -> None:
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_FUNCTION_LINES))
    tree = _tree(tmp_path, {"aba/long.py": "\n" * (MAX_MODULE_LINES + 1), "aba/f.py": f"def f():\n{body}\n"})
    assert [p.split(":")[0] for p in too_long(tree)] == ["aba/f.py", "aba/long.py"]


def test_every_top_level_source_folder_is_a_layer() -> None:
    folders = {p.parent.name for p in ROOT.glob("*/__init__.py")}
    assert folders <= set(FOLDERS) | {"tests"}, folders - set(FOLDERS)


def test_imports_only_go_down_and_the_product_never_names_the_lab() -> None:
    assert not violations(), "\n".join(violations())


def test_no_modules_import_each_other_in_a_circle() -> None:
    assert circles(module_graph()) == []


def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    tree = tmp_path / "tree"
    for folder in FOLDERS:
        (tree / folder).mkdir(parents=True)
    for rel, text in files.items():
        (tree / rel).parent.mkdir(parents=True, exist_ok=True)
        (tree / rel).write_text(text)
    return tree


@pytest.mark.parametrize(("module", "planted", "why"), [
    ("services/matcher/planted.py", "from services.sim.env import AbaSimEnv\n", "another service"),
    ("domain/planted.py", "def f():\n    from services.policy import model\n", "a higher layer"),
    ("runtime/planted.py", "from aba.loop import rollout\n", "a higher layer"),
    ("proto/planted.py", "import aba_runtime.transport\n", "a higher layer"),
    ("aba/planted.py", "from aba_lab.eval import protocol\n", "the lab"),
    ("services/sim/planted.py", "def f():\n    import aba_lab.bench.sim\n", "the lab"),
    ("aba/cli/planted.py", "import importlib\nGROUP = importlib.import_module('aba_lab.cli')\n", "names the lab"),
])
def test_a_planted_violation_is_found(tmp_path: Path, module: str, planted: str, why: str) -> None:
    tree = _tree(tmp_path, {module: planted, "services/sim/env.py": "class AbaSimEnv: ...\n"})
    found = violations(tree)
    assert len(found) == 1 and why in found[0], found


def test_a_planted_circle_is_found(tmp_path: Path) -> None:
    tree = _tree(tmp_path, {"aba/a.py": "from aba import b\n", "aba/b.py": "def f():\n    import aba.a\n",
                            "aba/c.py": "import aba.a\n"})
    assert circles(module_graph(tree)) == [["aba.a", "aba.b"]]
