"""protocols.geometry: one convention for angles, SE(2) compose / inverse / relative."""

from __future__ import annotations

import math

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
