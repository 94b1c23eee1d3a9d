"""The error tree in docs/architecture.md is the one the code defines, class for class."""

from __future__ import annotations

import ast
import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
PACKAGES = ("protocols", "convoy_runtime", "robots", "offboard")


def _code_tree() -> dict[str, tuple[str, str]]:
    """Every class deriving (by name, through any depth) from ConvoyError: name -> (base, file)."""
    classes: dict[str, tuple[list[str], str]] = {}
    for package in PACKAGES:
        for path in (REPO / package).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.ClassDef):
                    bases = [b.id if isinstance(b, ast.Name) else getattr(b, "attr", "")
                             for b in node.bases]
                    classes[node.name] = (bases, str(path.relative_to(REPO)))
    family = {"ConvoyError": ("", classes["ConvoyError"][1])}
    grew = True
    while grew:
        grew = False
        for name, (bases, where) in classes.items():
            parent = next((b for b in bases if b in family), None)
            if name not in family and parent is not None:
                family[name] = (parent, where)
                grew = True
    return family


def _doc_tree() -> dict[str, tuple[str, str]]:
    text = (REPO / "docs" / "architecture.md").read_text()
    block = text.split("## Errors", 1)[1].split("```", 2)[1]
    tree: dict[str, tuple[str, str]] = {}
    stack: list[tuple[int, str]] = []
    for line in block.strip().splitlines():
        match = re.match(r"^([│ ├└─]*)(\w+)\s+(\S+)", line)
        assert match, f"unreadable line in the tree: {line!r}"
        depth = len(match.group(1)) // 4
        name, where = match.group(2), match.group(3)
        while stack and stack[-1][0] >= depth:
            stack.pop()
        tree[name] = (stack[-1][1] if stack else "", where)
        stack.append((depth, name))
    return tree


def test_the_documented_error_tree_is_the_code() -> None:
    assert _doc_tree() == _code_tree()


def test_the_tree_reader_sees_a_missing_class() -> None:
    code = _code_tree()
    assert "DecodeError" in code and code["DecodeError"][0] == "ProtocolError"
    assert code["SecurityError"][0] == "ConfigError"
