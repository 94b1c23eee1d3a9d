"""The layers of the code, checked on every import (module level and inside functions).

Bottom to top::

    protocols  <-  convoy_runtime.engine  <-  robots | offboard  <-  convoy_runtime.tools  <-  convoy_runtime.cli

A module may import its own layer and the layers below it; ``robots`` and ``offboard`` do not
import each other. No module registers others through ``importlib``, and no two modules import
each other, directly or round a longer loop. ``docs/architecture.md`` draws the same map.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PACKAGES = ("protocols", "convoy_runtime", "robots", "offboard")

#: (layer, rank): a module may import modules of a rank below its own, and of its own layer.
LAYERS: tuple[tuple[str, int], ...] = (
    ("protocols", 0),
    ("convoy_runtime.engine", 1),
    ("convoy_runtime", 1),  # the package's own __init__ (the version), below everything else
    ("robots", 2),
    ("offboard", 2),
    ("convoy_runtime.tools", 3),
    ("convoy_runtime.cli", 4),
)


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _layer(module: str) -> tuple[str, int] | None:
    best: tuple[str, int] | None = None
    for name, rank in LAYERS:
        if (module == name or module.startswith(name + ".")) and (
            best is None or len(name) > len(best[0])
        ):
            best = (name, rank)
    return best


def _sources() -> list[Path]:
    files: list[Path] = []
    for package in PACKAGES:
        files += sorted((REPO / package).rglob("*.py"))
    return files


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every import of a project module in ``path``."""
    tree = ast.parse(path.read_text(), filename=str(path))
    module = _module_name(path)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                target = ".".join([*base, node.module] if node.module else base)
            else:
                target = node.module or ""
            found.append((node.lineno, target))
            # ``from convoy_runtime import engine`` imports the subpackage ``engine``.
            found += [(node.lineno, f"{target}.{alias.name}") for alias in node.names
                      if _layer(f"{target}.{alias.name}") not in (None, _layer(target))]
    return [(line, name) for line, name in found if name.split(".")[0] in PACKAGES]


def _project_modules() -> set[str]:
    return {_module_name(path) for path in _sources()}


def _resolve(name: str, modules: set[str]) -> str | None:
    """The project module ``name`` means (``a.b.c`` may be the name ``c`` in module ``a.b``)."""
    while name:
        if name in modules:
            return name
        name = name.rpartition(".")[0]
    return None


def test_every_import_goes_down_the_layers() -> None:
    broken = []
    for path in _sources():
        here = _layer(_module_name(path))
        assert here is not None, f"{path} is in no layer"
        for line, target in _imports(path):
            there = _layer(target)
            if there is None:
                continue
            sideways = there[1] == here[1] and there[0] != here[0]
            if there[1] > here[1] or sideways:
                broken.append(f"{path.relative_to(REPO)}:{line}: {here[0]} imports {target}")
    assert not broken, "imports against the layers:\n" + "\n".join(broken)


def test_no_module_loads_another_through_importlib() -> None:
    found = []
    for path in _sources():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call):
                func = node.func
                name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
                if name in ("import_module", "__import__"):
                    found.append(f"{path.relative_to(REPO)}:{node.lineno}")
    assert not found, "modules loaded by name: " + ", ".join(found)


def test_no_import_circles() -> None:
    modules = _project_modules()
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for path in _sources():
        here = _module_name(path)
        for _line, target in _imports(path):
            resolved = _resolve(target, modules)
            if resolved is not None and resolved != here and not here.startswith(resolved + "."):
                # A module importing its own package's __init__ is the package's face, no circle.
                graph[here].add(resolved)
    circles = []
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                circles.append(" -> ".join([*stack[stack.index(nxt):], nxt]))
            elif nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node)
    assert not circles, "import circles:\n" + "\n".join(circles)


@pytest.mark.parametrize(
    ("importer", "target", "allowed"),
    [
        ("robots.agent", "convoy_runtime.engine.bus", True),
        ("robots.agent", "offboard.service", False),
        ("convoy_runtime.engine.topology", "robots.follower", False),
        ("convoy_runtime.tools.demo", "robots.agent", True),
        ("protocols.keys", "convoy_runtime.engine.errors", False),
        ("convoy_runtime.tools.sim.world", "convoy_runtime.cli.app", False),
    ],
)
def test_the_layer_rule_itself(importer: str, target: str, allowed: bool) -> None:
    here, there = _layer(importer), _layer(target)
    assert here is not None and there is not None
    ok = there[1] < here[1] or there[0] == here[0]
    assert ok is allowed
