"""protocols.geometry: one convention for angles, SE(2) compose / inverse / relative."""

from __future__ import annotations

import ast
import math
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from protocols.geometry import compose, inverse, relative, wrap_angle

finite = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False)
poses = st.tuples(finite, finite, st.floats(min_value=-20.0, max_value=20.0))


def _close(a: tuple[float, float, float], b: tuple[float, float, float]) -> bool:
    return (math.isclose(a[0], b[0], abs_tol=1e-6) and math.isclose(a[1], b[1], abs_tol=1e-6)
            and abs(wrap_angle(a[2] - b[2])) < 1e-9)


def test_the_interval_is_half_open_at_minus_pi() -> None:
    assert wrap_angle(math.pi) == math.pi
    assert wrap_angle(-math.pi) == math.pi
    assert wrap_angle(3 * math.pi) == math.pi
    assert wrap_angle(0.5) == 0.5
    assert math.isclose(wrap_angle(2 * math.pi + 0.25), 0.25)
    assert math.isnan(wrap_angle(math.inf)) and math.isnan(wrap_angle(math.nan))


@given(st.floats(min_value=-1e9, max_value=1e9))
def test_wrapping_keeps_the_direction(angle: float) -> None:
    wrapped = wrap_angle(angle)
    assert -math.pi < wrapped <= math.pi
    assert math.isclose(math.cos(wrapped), math.cos(angle), abs_tol=1e-6)
    assert math.isclose(math.sin(wrapped), math.sin(angle), abs_tol=1e-6)


def test_compose_by_hand() -> None:
    # A robot at (1, 2) facing +y; a point 1 m ahead of it and turned a further quarter.
    x, y, yaw = compose((1.0, 2.0, math.pi / 2), (1.0, 0.0, math.pi / 2))
    assert (x, y) == pytest.approx((1.0, 3.0)) and yaw == pytest.approx(math.pi)


@given(poses, poses)
def test_relative_undoes_compose(a: tuple[float, float, float],
                                 b: tuple[float, float, float]) -> None:
    assert _close(compose(a, relative(a, b)), b)
    assert _close(relative(a, compose(a, b)), (b[0], b[1], wrap_angle(b[2])))


@given(poses)
def test_inverse_is_the_identity_both_ways(a: tuple[float, float, float]) -> None:
    assert _close(compose(a, inverse(a)), (0.0, 0.0, 0.0))
    assert _close(compose(inverse(a), a), (0.0, 0.0, 0.0))


# -- one copy: no SE(2) or angle wrapping written again elsewhere ------------------------------

REPO = Path(__file__).resolve().parents[2]
SCANNED = ("robots", "convoy_runtime")
NOT_YET = {
    # Their per-tick cores are being moved into the engine as one class; until then they keep
    # their own rotations.
    "robots/follower.py",
    "convoy_runtime/tools/sim/lockstep.py",
    "convoy_runtime/tools/sim/topology_lockstep.py",
    # Pure pursuit turns the look-ahead point into the robot's frame inline, in the hot loop
    # of the leader's tracker.
    "convoy_runtime/engine/control/pursuit.py",
}
_COPY_NAMES = {"compose", "inverse", "invert", "relative", "wrap_angle", "wrap", "normalize_angle",
               "normalise_angle", "angle_wrap", "angle_diff"}


def _is_math(node: ast.expr, name: str) -> bool:
    return (isinstance(node, ast.Attribute) and node.attr == name
            and isinstance(node.value, ast.Name) and node.value.id == "math")


def _is_math_call(node: ast.expr, name: str) -> bool:
    return isinstance(node, ast.Call) and _is_math(node.func, name)


def _is_full_turn(node: ast.expr) -> bool:
    """``math.tau`` or ``2 * math.pi`` (either order)."""
    if _is_math(node, "tau"):
        return True
    return (isinstance(node, ast.BinOp) and isinstance(node.op, ast.Mult)
            and any(_is_math(side, "pi") for side in (node.left, node.right))
            and any(isinstance(side, ast.Constant) and side.value == 2
                    for side in (node.left, node.right)))


def _copies(source: str) -> list[tuple[int, str]]:
    """(line, what) of every SE(2) or angle-wrapping copy in ``source``."""
    found: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            if node.name.lstrip("_") in _COPY_NAMES:
                found.append((node.lineno, f"def {node.name}"))
        elif isinstance(node, ast.ImportFrom) and node.module == "protocols.messages":
            # The messages re-export it for older imports only.
            if any(alias.name == "wrap_angle" for alias in node.names):
                found.append((node.lineno, "wrap_angle from protocols.messages"))
        elif _is_math_call(node, "remainder") and len(node.args) == 2 and _is_full_turn(
                node.args[1]):
            found.append((node.lineno, "math.remainder(angle, full turn)"))
        elif isinstance(node, ast.BinOp) and isinstance(node.op, ast.Mod) and _is_full_turn(
                node.right):
            found.append((node.lineno, "angle % full turn"))
        elif (_is_math_call(node, "atan2") and len(node.args) == 2
              and _is_math_call(node.args[0], "sin") and _is_math_call(node.args[1], "cos")):
            found.append((node.lineno, "atan2(sin, cos)"))
        elif (isinstance(node, ast.Assign) and isinstance(node.value, ast.Tuple)
              and len(node.value.elts) == 2 and _is_math_call(node.value.elts[0], "cos")
              and _is_math_call(node.value.elts[1], "sin")):
            found.append((node.lineno, "c, s = cos, sin (a hand-made rotation)"))
    return found


def test_no_copy_of_the_geometry_outside_protocols_geometry() -> None:
    """robots/ and convoy_runtime/ compose, invert and wrap through protocols.geometry only."""
    found = []
    for package in SCANNED:
        for path in sorted((REPO / package).rglob("*.py")):
            rel = path.relative_to(REPO).as_posix()
            if rel in NOT_YET:
                continue
            found += [f"{rel}:{line}: {what}" for line, what in _copies(path.read_text())]
    assert not found, "geometry written again (use protocols.geometry):\n" + "\n".join(found)


@pytest.mark.parametrize("copy", [
    "def compose(base, x, y, yaw):\n    return base\n",
    "def _inverse(p):\n    return p\n",
    "import math\nyaw = math.remainder(a + b, math.tau)\n",
    "import math\nyaw = (a + math.pi) % (2 * math.pi) - math.pi\n",
    "import math\nyaw = math.atan2(math.sin(a), math.cos(a))\n",
    "import math\nc, s = math.cos(yaw), math.sin(yaw)\n",
    "from protocols.messages import wrap_angle\n",
])
def test_the_scan_sees_each_kind_of_copy(copy: str) -> None:
    assert _copies(copy), copy


def test_the_scan_finds_the_one_real_copy() -> None:
    # protocols/geometry.py is the copy (outside the scanned packages): the scan sees it.
    whats = {what for _, what in _copies((REPO / "protocols" / "geometry.py").read_text())}
    assert {"def compose", "def inverse", "def relative", "def wrap_angle",
            "math.remainder(angle, full turn)"} <= whats
