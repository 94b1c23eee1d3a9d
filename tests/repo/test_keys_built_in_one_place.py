"""Keys are built and taken apart by protocols/keys.py only: no hand-made key string elsewhere.

A key written by hand (``f"convoy/@v1/{fleet}/*/alive"``) skips the id checks and the key-space
table, and drifts when the space changes; so does cutting one apart with ``key.split("/")[3]``.
This scans every module outside ``protocols/keys.py`` (docstrings aside, which may show keys).
"""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
PACKAGES = ("protocols", "convoy_runtime", "robots", "offboard")
ROOT_CHUNK = "convoy/@v1"


def _docstrings(tree: ast.AST) -> set[int]:
    ids = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                ids.add(id(body[0].value))
        if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant):
            ids.add(id(node.value))  # a bare string after an assignment documents it
    return ids


def hand_made_keys(source: str) -> list[int]:
    """Lines of ``source`` that build a key by hand or cut one apart at its slashes."""
    tree = ast.parse(source)
    docs = _docstrings(tree)
    lines = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            if id(node) not in docs and ROOT_CHUNK in node.value:
                lines.append(node.lineno)
        elif isinstance(node, ast.Subscript) and isinstance(node.value, ast.Call):
            call = node.value
            if (isinstance(call.func, ast.Attribute) and call.func.attr == "split"
                    and call.args and isinstance(call.args[0], ast.Constant)
                    and call.args[0].value == "/"
                    and "key" in ast.unparse(call.func.value).lower()):
                lines.append(node.lineno)
    return sorted(set(lines))


def test_no_module_builds_or_cuts_keys_by_hand() -> None:
    found = []
    for package in PACKAGES:
        for path in sorted((REPO / package).rglob("*.py")):
            if path == REPO / "protocols" / "keys.py":
                continue
            for line in hand_made_keys(path.read_text()):
                found.append(f"{path.relative_to(REPO)}:{line}")
    assert not found, "keys made or parsed by hand (use protocols.keys): " + ", ".join(found)


def test_the_scan_sees_what_it_looks_for() -> None:
    source = '''
"""A docstring may show convoy/@v1/lab/r1/pose."""
def f(fleet, key):
    watch(f"convoy/@v1/{fleet}/*/alive")
    robot = key.split("/")[3]
    path = "a/b".split("/")[0]
'''
    assert hand_made_keys(source) == [4, 5]
