"""No code in gsctl/ reads a file in a way that can run code stored in it.

Checkpoints, pretrained weights and replay files come from other machines and other people.
Pickle (which `torch.load` uses unless `weights_only=True`), `eval` / `exec`, `yaml.load`
without a safe loader and `np.load(allow_pickle=True)` all run whatever such a file holds,
so the package's source is parsed (not grepped: a comment or a `.eval()` of a torch module
must not count) and every use of them is listed. A subclass of `pickle.Unpickler` counts
as well: what its `find_class` lets through is for a reviewer to judge, not this scan.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import gsctl

PACKAGE_DIR = Path(gsctl.__file__).resolve().parent
SOURCE_ROOT = PACKAGE_DIR.parent

TORCH_LOADS = {"torch.load", "torch.serialization.load"}
PICKLE_LOADS = {
    f"{module}.{name}"
    for module in ("pickle", "_pickle", "cPickle", "dill", "cloudpickle")
    for name in ("load", "loads", "Unpickler")
} | {"joblib.load", "pandas.read_pickle", "marshal.load", "marshal.loads", "shelve.open"}
BUILTIN_RUNS = {"builtins.eval", "builtins.exec"}
YAML_LOADS = {"yaml.load", "yaml.load_all"}
YAML_UNSAFE = {"yaml.unsafe_load", "yaml.unsafe_load_all", "yaml.full_load", "yaml.full_load_all"}
YAML_SAFE_LOADERS = {"yaml.SafeLoader", "yaml.CSafeLoader", "yaml.BaseLoader", "yaml.CBaseLoader"}
NUMPY_LOADS = {"numpy.load"}
WATCHED = TORCH_LOADS | PICKLE_LOADS | BUILTIN_RUNS | YAML_LOADS | YAML_UNSAFE | NUMPY_LOADS


@dataclass(frozen=True)
class Load:
    """One call (or other use) of a function that reads data which can hold code."""

    where: str
    """file:line."""
    name: str
    """The function, fully qualified (`torch.load`, `builtins.eval`)."""
    problem: str
    """Why it can run code from the file; empty when it cannot."""


def _imported_names(tree: ast.Module) -> dict[str, str]:
    """Local name -> what it is bound to by the module's imports (inside functions too)."""
    names = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.asname:
                    names[alias.asname] = alias.name
                else:  # `import a.b` binds `a`
                    root = alias.name.split(".")[0]
                    names[root] = root
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for alias in node.names:
                names[alias.asname or alias.name] = f"{node.module}.{alias.name}"
    return names


def _bound_names(tree: ast.Module) -> set[str]:
    """Every name the module binds itself, anywhere in it (a function's `eval` argument is
    not the builtin; a module that binds one of those names anywhere is read as not using
    the builtin at all, which is good enough for a package that binds none of them)."""
    bound = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            bound.add(node.name)
        elif isinstance(node, ast.arg):
            bound.add(node.arg)
        elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            bound.add(node.id)
    return bound


def _qualified(node: ast.expr, imported: dict[str, str], bound: set[str]) -> str | None:
    """`np.load` -> "numpy.load", `eval` -> "builtins.eval"; None for anything that is not
    a module-level name (`net.eval`, `self.load`, a call's result)."""
    attributes = []
    while isinstance(node, ast.Attribute):
        attributes.append(node.attr)
        node = node.value
    if not isinstance(node, ast.Name):
        return None
    if node.id in imported:
        base = imported[node.id]
    elif node.id in bound:
        return None
    else:
        base = f"builtins.{node.id}"
    return ".".join([base, *reversed(attributes)])


def _keyword(call: ast.Call, name: str) -> ast.expr | None:
    """The value of `call`'s keyword argument `name`, None if not given by name."""
    return next((k.value for k in call.keywords if k.arg == name), None)


def _is_constant(node: ast.expr | None, value: bool) -> bool:
    """`node` is the literal `value` (True or False), not an expression that may be."""
    return isinstance(node, ast.Constant) and node.value is value


def _problem(name: str, call: ast.Call | None, imported: dict[str, str], bound: set[str]) -> str:
    """Why this use of `name` (`call` None: referenced, not called) can run code; "" if not."""
    if name in PICKLE_LOADS:  # a subclass's find_class is only as safe as what it lets through
        return "unpickling can run code stored in the data"
    if name in BUILTIN_RUNS:
        return f"{name.removeprefix('builtins.')} runs code"
    if name in YAML_UNSAFE:
        return "this yaml loader builds arbitrary Python objects"
    if call is None:
        return "used other than by a direct call, so its arguments cannot be checked"
    if name in TORCH_LOADS:
        if _is_constant(_keyword(call, "weights_only"), True):
            return ""
        return "torch.load without weights_only=True unpickles arbitrary objects"
    if name in YAML_LOADS:
        loader = _keyword(call, "Loader") or (call.args[1] if len(call.args) > 1 else None)
        if loader is not None and _qualified(loader, imported, bound) in YAML_SAFE_LOADERS:
            return ""
        return "yaml.load without a safe Loader builds arbitrary Python objects"
    if name in NUMPY_LOADS:
        allow = _keyword(call, "allow_pickle") or (call.args[2] if len(call.args) > 2 else None)
        hidden = any(k.arg is None for k in call.keywords)  # **kwargs may carry allow_pickle
        if (allow is None and not hidden) or _is_constant(allow, False):
            return ""  # numpy's default, allow_pickle=False
        return "np.load with allow_pickle unpickles object arrays"
    raise AssertionError(name)


def scan_source(source: str, filename: str) -> list[Load]:
    """Every use of a watched function in `source`, safe or not, in line order."""
    tree = ast.parse(source, filename=filename)
    imported, bound = _imported_names(tree), _bound_names(tree)
    calls = {id(n.func): n for n in ast.walk(tree) if isinstance(n, ast.Call)}
    found = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.Name | ast.Attribute) or isinstance(node.ctx, ast.Store):
            continue
        name = _qualified(node, imported, bound)
        if name not in WATCHED:
            continue
        problem = _problem(name, calls.get(id(node)), imported, bound)
        found.append(Load(f"{filename}:{node.lineno}", name, problem))
    return sorted(found, key=lambda load: int(load.where.rpartition(":")[2]))


def scan_package() -> tuple[list[Path], list[Load]]:
    """The package's modules and every watched use in them."""
    files = sorted(PACKAGE_DIR.rglob("*.py"))
    loads = []
    for path in files:
        filename = path.relative_to(SOURCE_ROOT).as_posix()
        loads += scan_source(path.read_text(encoding="utf-8"), filename)
    return files, loads


def _flagged(source: str) -> list[str]:
    """The names of the uses in `source` that can run code from a file."""
    return [load.name for load in scan_source(source, "sample.py") if load.problem]


def test_the_scan_tells_loads_that_run_code_from_those_that_do_not() -> None:
    unsafe = """
import pickle as pk
import numpy as np
import yaml
from torch import load
import torch

torch.load(f)
torch.load(f, weights_only=False)
load(f, map_location="cpu")
pk.loads(data)
np.load(f, allow_pickle=True)
yaml.load(text)
yaml.load(text, Loader=yaml.FullLoader)
eval(text)
exec(text)
reader = torch.load


class Restricted(pk.Unpickler):
    pass
"""
    assert _flagged(unsafe) == [
        "torch.load",
        "torch.load",
        "torch.load",
        "pickle.loads",
        "numpy.load",
        "yaml.load",
        "yaml.load",
        "builtins.eval",
        "builtins.exec",
        "torch.load",
        "pickle.Unpickler",
    ]
    safe = """
import numpy as np
import torch
import yaml

torch.load(f, map_location="cpu", weights_only=True)
np.load(f)
np.load(f, allow_pickle=False)
yaml.load(text, Loader=yaml.SafeLoader)
yaml.safe_load(text)
net.eval()
torch.nn.Linear(1, 1).eval()


def run(eval):
    return eval(1)
"""
    assert _flagged(safe) == []
    assert len(scan_source(safe, "sample.py")) == 4


def test_the_scan_reads_every_module_and_finds_the_torch_loads() -> None:
    files, loads = scan_package()
    assert len(files) > 30
    assert {
        PACKAGE_DIR / "train" / "checkpoints.py",
        PACKAGE_DIR / "model" / "backbones.py",
    } <= set(files)
    torch_loads = {load.where.partition(":")[0] for load in loads if load.name == "torch.load"}
    assert {"gsctl/train/checkpoints.py", "gsctl/model/backbones.py"} <= torch_loads


def test_nothing_in_gsctl_can_run_code_from_a_file() -> None:
    _, loads = scan_package()
    offenders = [f"{load.where}: {load.name}: {load.problem}" for load in loads if load.problem]
    assert not offenders, "loads that can run code from a file:\n" + "\n".join(offenders)
