"""The package's shape, checked on its source (AST): dependencies point one way, no module reaches into another's
private names, modules and functions stay a readable size, and the LeRobot-internals fence holds."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
#: Source folder → the package it installs as (pyproject's package-dir).
ROOTS = {"lerobot_dagger": "lerobot_dagger", "envs": "lerobot_dagger.envs", "policies": "lerobot_dagger.policies"}
MAX_MODULE_LINES = 600
MAX_FUNCTION_LINES = 80


def _modules() -> dict[str, Path]:
    out = {}
    for folder, package in ROOTS.items():
        for path in sorted((REPO / folder).rglob("*.py")):
            parts = list(path.relative_to(REPO / folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join([package, *parts])] = path
    return out


MODULES = _modules()


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(tree: ast.AST):
    """(imported module, names) of every import statement at any depth, except under `if TYPE_CHECKING:`."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.If) and _is_type_checking(node):
            stack.extend(node.orelse)
            continue
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, []
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            yield node.module, [a.name for a in node.names]
        stack.extend(ast.iter_child_nodes(node))


def _packages_run(target: str, importer: str) -> list[str]:
    """The packages whose `__init__` importing `target` runs first: its parents, except those `importer` is inside
    (already being imported when it runs)."""
    parts = target.split(".")
    parents = [".".join(parts[:k]) for k in range(1, len(parts))]
    return [p for p in parents if p in MODULES and not importer.startswith(p + ".")]


def _graph() -> tuple[dict[str, set[str]], list[str]]:
    graph, private = {m: set() for m in MODULES}, []
    for name, path in MODULES.items():
        for module, names in _imports(ast.parse(path.read_text())):
            targets = [module] + [f"{module}.{n}" for n in names]
            targets += [p for t in targets for p in _packages_run(t, name)]
            graph[name] |= {t for t in targets if t in MODULES and t != name}
            if module in MODULES and module != name:
                private += [
                    f"{name} imports {module}.{n}" for n in names if n.startswith("_") and not n.startswith("__")
                ]
    return graph, private


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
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

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_the_scan_sees_the_package():
    assert {"lerobot_dagger.recorder", "lerobot_dagger.envs.registry", "lerobot_dagger.policies"} <= set(MODULES)
    graph, _ = _graph()
    assert "lerobot_dagger.provenance" in graph["lerobot_dagger.recorder"]
    # the detector finds a planted cycle
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    # importing a package's submodule runs the package's __init__ first (a cycle through a re-exporting __init__)
    assert "lerobot_dagger.strategies" in graph["lerobot_dagger.collection"]
    assert "lerobot_dagger.strategies" not in graph["lerobot_dagger.strategies.stagger"]  # already running there


def test_no_import_cycles():
    graph, _ = _graph()
    assert _cycles(graph) == []


def test_no_module_imports_another_modules_private_names():
    _, private = _graph()
    assert private == []


def test_modules_and_functions_stay_readable():
    too_long = []
    for name, path in MODULES.items():
        source = path.read_text()
        if len(source.splitlines()) > MAX_MODULE_LINES:
            too_long.append(f"{name}: {len(source.splitlines())} lines")
        for node in ast.walk(ast.parse(source)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                body = node.body[1:] if ast.get_docstring(node) else node.body
                lines = node.end_lineno - body[0].lineno + 1 if body else 0
                if lines > MAX_FUNCTION_LINES:
                    too_long.append(f"{name}.{node.name}: {lines} lines")
    assert too_long == []


def test_lerobot_internals_stay_behind_the_fence():
    """Private LeRobot names (`lerobot.x._y`, `obj._private` of LeRobot objects) appear only in `lerobot_compat`."""
    offenders = []
    for name, path in MODULES.items():
        if name.startswith("lerobot_dagger.lerobot_compat"):
            continue
        tree = ast.parse(path.read_text())
        for module, names in _imports(tree):
            if module.startswith("lerobot.") and (
                any(p.startswith("_") for p in module.split(".")) or any(n.startswith("_") for n in names)
            ):
                offenders.append(f"{name}: from {module} import {names}")
            if module == "lerobot.scripts.lerobot_train" and name != "lerobot_dagger.training":
                offenders.append(f"{name} imports the trainer script")
    assert offenders == []


@pytest.mark.parametrize("path", sorted(MODULES.values()), ids=lambda p: str(p.relative_to(REPO)))
def test_every_module_has_a_docstring(path):
    assert ast.get_docstring(ast.parse(path.read_text())), path


def test_the_fence_refuses_another_lerobot_version():
    from lerobot_dagger.lerobot_compat import LEROBOT_VERSION, check_lerobot_version

    check_lerobot_version(LEROBOT_VERSION)
    with pytest.raises(ImportError, match=r"needs lerobot==0\.6\.1.*found lerobot 0\.7\.0"):
        check_lerobot_version("0.7.0")
