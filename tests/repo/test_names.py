"""Names in the code: no one-letter attributes, typed driver links, one class name per concept."""

from __future__ import annotations

import ast
import collections
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PACKAGES = ("protocols", "convoy_runtime", "robots", "offboard")

ONE_LETTER_LEFT = {
    # The filters' and histories' own notation (state x, covariance P, arrays t, x, y, v, w, s,
    # m), kept with the equations they implement.
    "convoy_runtime/engine/control/estimator.py",
    "convoy_runtime/engine/control/history.py",
    "convoy_runtime/engine/control/pursuit.py",
}
CLASS_CLASHES_LEFT = {
    # name: the modules that still define it (each a different thing).
    "Reliability": {"protocols/keys.py", "convoy_runtime/tools/operator/ros2/rmw_zenoh.py"},
    "Column": {"protocols/messages.py", "convoy_runtime/tools/sim/scenario.py"},
    "Segment": {"convoy_runtime/tools/sim/scenario.py", "convoy_runtime/tools/sim/world_map.py"},
}


def _sources(*packages: str) -> list[Path]:
    return [p for package in packages for p in sorted((REPO / package).rglob("*.py"))]


def _one_letter_attributes(source: str) -> list[tuple[int, str]]:
    """(line, name) of every one-letter attribute (``self.s = …``, a class field, a slot);
    a leading underscore does not count as a letter."""
    found: list[tuple[int, str]] = []

    def short(name: str) -> bool:
        return len(name.lstrip("_")) == 1

    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Assign | ast.AnnAssign | ast.AugAssign):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            for target in targets:
                for elt in target.elts if isinstance(target, ast.Tuple) else [target]:
                    if (isinstance(elt, ast.Attribute) and isinstance(elt.value, ast.Name)
                            and elt.value.id == "self" and short(elt.attr)):
                        found.append((node.lineno, f"self.{elt.attr}"))
        if isinstance(node, ast.ClassDef):
            for item in node.body:
                if (isinstance(item, ast.AnnAssign) and isinstance(item.target, ast.Name)
                        and short(item.target.id)):
                    found.append((item.lineno, f"{node.name}.{item.target.id}"))
                if (isinstance(item, ast.Assign) and any(
                        isinstance(t, ast.Name) and t.id == "__slots__" for t in item.targets)
                        and isinstance(item.value, ast.Tuple | ast.List)):
                    found += [(item.lineno, f"{node.name}.{e.value}") for e in item.value.elts
                              if isinstance(e, ast.Constant) and isinstance(e.value, str)
                              and short(e.value)]
    return found


def test_no_one_letter_attributes() -> None:
    found = []
    for path in _sources("robots", "convoy_runtime"):
        rel = path.relative_to(REPO).as_posix()
        if rel not in ONE_LETTER_LEFT:
            found += [f"{rel}:{line}: {name}" for line, name in
                      _one_letter_attributes(path.read_text())]
    assert not found, "one-letter attributes:\n" + "\n".join(found)


@pytest.mark.parametrize("source", [
    "class A:\n    def __init__(self, settings):\n        self.s = settings\n",
    "class A:\n    def f(self):\n        self._x, self.speed = 1, 2\n",
    "class A:\n    x: float = 0.0\n",
    "class A:\n    __slots__ = ('speed', 'v')\n",
])
def test_the_scan_sees_one_letter_attributes(source: str) -> None:
    assert _one_letter_attributes(source)


def test_the_driver_links_are_typed() -> None:
    """The agent's and the leader's Arduino link and the leader's URG driver are a class or a
    Protocol, not ``Any``."""
    found = []
    for path in _sources("robots"):
        if path.name == "follower.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.arg | ast.AnnAssign) and node.annotation is not None:
                name = node.arg if isinstance(node, ast.arg) else ast.unparse(node.target)
                if name.rpartition(".")[2].lstrip("_") in ("link", "urg") and "Any" in ast.unparse(
                        node.annotation):
                    found.append(f"{path.relative_to(REPO)}:{node.lineno}: {name}")
    assert not found, "untyped links:\n" + "\n".join(found)


def test_a_class_name_means_one_thing() -> None:
    """No two modules define a public class of the same name, but those named as left."""
    where: dict[str, set[str]] = collections.defaultdict(set)
    for path in _sources(*PACKAGES):
        for node in ast.parse(path.read_text()).body:
            if isinstance(node, ast.ClassDef) and not node.name.startswith("_"):
                where[node.name].add(path.relative_to(REPO).as_posix())
    clashes = {name: files for name, files in where.items() if len(files) > 1}
    assert "Role" not in clashes and "PathReference" not in clashes, clashes
    assert clashes == CLASS_CLASHES_LEFT
