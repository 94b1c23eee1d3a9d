"""Rules the test suite keeps (issue 15): one way to start a child process, and no sleep
written as a wait.

Every child process of a test is started by ``tests/conftest.py``'s :func:`start_process`
(through the ``router`` or ``processes`` fixtures, or directly for a module-scoped run), which
makes it die with the test process and gives it this checkout's environment; a wait polls a
condition that can become true (``wait_for(lambda: False, ...)`` is a sleep).
"""

from __future__ import annotations

import ast
from pathlib import Path

TESTS = Path(__file__).resolve().parents[1]
FACTORY = TESTS / "conftest.py"


def _sources() -> list[tuple[Path, ast.Module]]:
    return [(p, ast.parse(p.read_text(), str(p))) for p in sorted(TESTS.rglob("*.py"))]


def _is_popen(node: ast.AST) -> bool:
    return isinstance(node, ast.Call) and (
        (isinstance(node.func, ast.Attribute) and node.func.attr == "Popen")
        or (isinstance(node.func, ast.Name) and node.func.id == "Popen"))


def test_child_processes_are_started_by_the_one_factory() -> None:
    found = [f"{p.relative_to(TESTS)}:{node.lineno}" for p, tree in _sources() if p != FACTORY
             for node in ast.walk(tree) if _is_popen(node)]
    assert not found, f"start child processes with tests.conftest.start_process: {found}"


def test_the_rule_sees_a_popen() -> None:
    tree = ast.parse("import subprocess\nsubprocess.Popen(['true'])\n")
    assert any(_is_popen(node) for node in ast.walk(tree))


def _never_true_waits(tree: ast.Module) -> list[int]:
    lines = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Lambda):
            body = node.args[0].body
            if isinstance(body, ast.Constant) and body.value is False:
                lines.append(node.lineno)
    return lines


def test_no_wait_polls_a_condition_that_cannot_become_true() -> None:
    found = [f"{p.relative_to(TESTS)}:{line}" for p, tree in _sources()
             for line in _never_true_waits(tree)]
    assert not found, f"a wait for a predicate that is always False is a sleep: {found}"


def test_the_rule_sees_a_sleep_written_as_a_wait() -> None:
    tree = ast.parse("fleet.wait_for(lambda: False, timeout_s=22.0)\n")
    assert _never_true_waits(tree) == [1]
