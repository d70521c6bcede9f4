"""Package boundaries: the simulator without torch, the networks and policies without pybullet,
no import cycle among gsctl's own modules (imports inside functions included), no import from
a higher layer (docs/architecture.md), only the entry points at the package's root, and no
module over MAX_LINES lines."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import gsctl

PACKAGE_DIR = Path(gsctl.__file__).resolve().parent
SOURCE_ROOT = PACKAGE_DIR.parent

# Run in a fresh interpreter: import `packages`' modules (each package and every module under
# it, found with pkgutil) one at a time, and report, as JSON, the modules imported and the
# first of them after whose import `forbidden` was loaded.
PROBE = """
import importlib, json, pkgutil, sys

packages, forbidden = {packages!r}, {forbidden!r}
names, culprit = [], None
for package in packages:
    module = importlib.import_module(package)
    found = [package]
    if hasattr(module, "__path__"):
        found += [m.name for m in pkgutil.walk_packages(module.__path__, package + ".")]
    for name in found:
        importlib.import_module(name)
        names.append(name)
        if culprit is None and forbidden in sys.modules:
            culprit = name
print(json.dumps({{"modules": names, "culprit": culprit, "loaded": forbidden in sys.modules}}))
"""


def fresh_import(packages: list[str], forbidden: str) -> dict:
    code = PROBE.format(packages=packages, forbidden=forbidden)
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=SOURCE_ROOT, check=False
    )
    assert done.returncode == 0, done.stderr
    # pybullet announces itself on stdout; the report is the last line.
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_the_simulator_imports_without_torch() -> None:
    report = fresh_import(["gsctl.sim.env", "gsctl.sim"], "torch")
    assert "gsctl.sim.env" in report["modules"] and len(report["modules"]) > 2
    assert not report["loaded"], f"importing {report['culprit']} loaded torch"


def test_the_scenes_import_without_pybullet_or_torch() -> None:
    for forbidden in ("pybullet", "torch"):
        report = fresh_import(["gsctl.scenes"], forbidden)
        assert {"gsctl.scenes.scenarios", "gsctl.scenes.vpg"} <= set(report["modules"])
        assert not report["loaded"], f"importing {report['culprit']} loaded {forbidden}"


def test_the_networks_and_policies_import_without_pybullet() -> None:
    report = fresh_import(["gsctl.model", "gsctl.agents"], "pybullet")
    assert {"gsctl.model.qnet", "gsctl.agents.dqn"} <= set(report["modules"])
    assert not report["loaded"], f"importing {report['culprit']} loaded pybullet"


# --- import cycles -----------------------------------------------------------------------------


def module_name(path: Path) -> str:
    parts = list(path.relative_to(SOURCE_ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _runtime_imports(tree: ast.Module) -> list[tuple[ast.Import | ast.ImportFrom, str]]:
    """Every import statement with where it runs ("module level" or "in f()"), inside
    functions and classes too, except those under `if TYPE_CHECKING:` (which never run)."""
    found: list[tuple[ast.Import | ast.ImportFrom, str]] = []

    def visit(node: ast.AST, scope: str) -> None:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            found.append((node, scope))
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            scope = f"in {node.name}()"
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            for child in node.orelse:
                visit(child, scope)
            return
        for child in ast.iter_child_nodes(node):
            visit(child, scope)

    visit(tree, "module level")
    return found


def import_graph() -> tuple[dict[str, set[str]], dict[tuple[str, str], str]]:
    """gsctl's modules -> the gsctl modules each imports, and where each edge comes from."""
    files = {module_name(f): f for f in sorted(PACKAGE_DIR.rglob("*.py"))}
    graph: dict[str, set[str]] = {name: set() for name in files}
    where: dict[tuple[str, str], str] = {}

    def add(source: str, target: str, node: ast.stmt, scope: str) -> None:
        if target in files and target != source:
            graph[source].add(target)
            rel = files[source].relative_to(SOURCE_ROOT)
            where.setdefault((source, target), f"{rel}:{node.lineno}, {scope}")

    for name, path in files.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node, scope in _runtime_imports(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    add(name, alias.name, node, scope)
                continue
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                base_name = ".".join([*base, *([node.module] if node.module else [])])
            else:
                base_name = node.module or ""
            for alias in node.names:
                submodule = f"{base_name}.{alias.name}"
                add(name, submodule if submodule in files else base_name, node, scope)
    return graph, where


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One shortest cycle through each strongly connected component that has one."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[list[str]] = []

    def connect(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                connect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                components.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            connect(v)

    cycles = []
    for component in components:
        members = set(component)
        found = (shortest_cycle_through(start, graph, members) for start in component)
        cycles.append(min((c for c in found if c), key=len))
    return cycles


def shortest_cycle_through(start: str, graph: dict[str, set[str]], members: set[str]):
    """The shortest path start -> ... -> start inside `members` (breadth-first), or None."""
    paths = {start: [start]}
    frontier = [start]
    while frontier:
        following = []
        for v in frontier:
            for w in sorted(graph[v] & members):
                if w == start:
                    return [*paths[v], start]
                if w not in paths:
                    paths[w] = [*paths[v], w]
                    following.append(w)
        frontier = following
    return None


def test_gsctl_has_no_import_cycle() -> None:
    graph, where = import_graph()
    assert len(graph) == len(list(PACKAGE_DIR.rglob("*.py")))
    assert sum(len(targets) for targets in graph.values()) > len(graph)  # the parse saw imports
    cycles = find_cycles(graph)
    lines = []
    for cycle in cycles:
        lines.append(" -> ".join(cycle))
        lines += [f"    {a} -> {b} ({where[a, b]})" for a, b in zip(cycle, cycle[1:], strict=False)]
    assert not cycles, "import cycles among gsctl's modules:\n" + "\n".join(lines)


# --- layers ------------------------------------------------------------------------------------

# The layers, each with the layers right below it (docs/architecture.md). A layer's modules
# may import their own layer and every layer below it, the layers those name included.
LAYERS: dict[str, tuple[str, ...]] = {
    "core": (),
    "scenes": ("core",),
    "sim": ("scenes",),
    "model": ("core",),
    "agents": ("model",),
    "loop": ("sim", "agents"),
    "train": ("loop",),
    "eval": ("train",),
    "tools": ("eval",),
    "cli": ("tools",),
}
ROOT_FILES = {"__init__.py", "__main__.py", "api.py", "py.typed"}
"""What gsctl/ itself holds besides the layers' packages: the package, `python -m gsctl` and
the Python API, which may import any layer."""
MAX_LINES = 700


def below(layer: str) -> set[str]:
    """The layers a layer's modules may import: itself and everything under it."""
    allowed = {layer}
    for lower in LAYERS[layer]:
        allowed |= below(lower)
    return allowed


def layer_of(module: str) -> str | None:
    """The layer of a gsctl module; None for the root modules (gsctl, __main__, api)."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in LAYERS else None


def test_the_layer_table_is_an_order() -> None:
    assert below("cli") == set(LAYERS)
    assert below("sim") == {"core", "scenes", "sim"}
    assert below("agents") == {"core", "model", "agents"}
    assert "sim" not in below("agents") and "model" not in below("sim")


def test_no_module_imports_a_higher_layer() -> None:
    graph, where = import_graph()
    layered = [name for name in graph if layer_of(name) is not None]
    assert {layer_of(name) for name in layered} == set(LAYERS)
    wrong = []
    for source in layered:
        allowed = below(layer_of(source))
        for target in sorted(graph[source]):
            # gsctl/__init__.py (its __version__) runs before any gsctl module anyway.
            if target == "gsctl":
                continue
            if layer_of(target) not in allowed:
                wrong.append(f"{source} -> {target} ({where[source, target]})")
    assert not wrong, "imports from a higher layer:\n" + "\n".join(wrong)


def test_the_package_root_holds_the_entry_points_and_the_layers_only() -> None:
    entries = [p for p in PACKAGE_DIR.iterdir() if p.name != "__pycache__"]
    assert {p.name for p in entries if p.is_file()} == ROOT_FILES
    assert {p.name for p in entries if p.is_dir()} == set(LAYERS)
    for layer in LAYERS:
        assert (PACKAGE_DIR / layer / "__init__.py").is_file(), layer


def test_no_module_is_over_the_line_limit() -> None:
    lengths = {
        path.relative_to(SOURCE_ROOT).as_posix(): len(path.read_text().splitlines())
        for path in sorted(PACKAGE_DIR.rglob("*.py"))
    }
    long = {path: count for path, count in lengths.items() if count > MAX_LINES}
    assert not long, f"modules over {MAX_LINES} lines: {long}"
