"""Tests for the distance guard and saturation."""

from __future__ import annotations

import pytest

from convoy_runtime.engine.control.guard import GuardLimits, SafetyGuard

pytestmark = pytest.mark.timeout(20)


def test_saturates_and_refuses_reverse() -> None:
    g = SafetyGuard(GuardLimits(v_max_mps=0.3, omega_max_radps=2.0, keep_curvature=False))
    out = g.apply(5.0, -9.0, t_s=0.0, gap_m=None)
    assert (out.v_mps, out.omega_radps) == (0.3, -2.0)
    assert g.apply(-1.0, 0.0, t_s=0.0, gap_m=None).v_mps == 0.0


def test_a_saturated_yaw_rate_slows_the_robot_onto_the_same_arc() -> None:
    g = SafetyGuard(GuardLimits(v_max_mps=0.3, omega_max_radps=2.0))
    out = g.apply(0.25, 2.5, t_s=0.0, gap_m=None)  # a 0.1 m radius arc
    assert out.omega_radps == 2.0
    assert out.v_mps == pytest.approx(0.2)
    assert out.v_mps / out.omega_radps == pytest.approx(0.25 / 2.5)
    # Over the speed limit only: the yaw rate stays.
    out = g.apply(0.6, 1.0, t_s=0.0, gap_m=None)
    assert (out.v_mps, out.omega_radps) == pytest.approx((0.3, 1.0))
    # Over both: the speed limit, then the yaw rate's share of it.
    out = g.apply(5.0, -9.0, t_s=0.0, gap_m=None)
    assert (out.v_mps, out.omega_radps) == pytest.approx((0.3 * 2.0 / 9.0, -2.0))
    # Within the limits nothing changes; standing, it turns in place at the limit.
    assert g.apply(0.25, 1.5, t_s=0.0, gap_m=None)[:2] == pytest.approx((0.25, 1.5))
    assert g.apply(0.0, 3.0, t_s=0.0, gap_m=None)[:2] == pytest.approx((0.0, 2.0))


def test_a_robot_held_by_the_gap_stops_rather_than_creeps() -> None:
    """Near its stopping point the gap's speed is 1.5/s × the free distance, an approach that
    never ends; within 5 mm of that point the robot stops instead."""
    g = SafetyGuard(GuardLimits(safety_distance_m=0.15, stop_margin_m=0.03))
    assert g.max_speed_for_gap(0.15 + 0.03 + 0.006) == pytest.approx(1.5 * 0.006)
    assert g.max_speed_for_gap(0.15 + 0.03 + 0.004) == 0.0
    out = g.apply(0.2, 0.0, t_s=0.0, gap_m=0.15 + 0.03 + 0.004)
    assert out.v_mps == 0.0 and out.gap_limited


def test_acceleration_limit() -> None:
    g = SafetyGuard(GuardLimits(a_max_mps2=0.5, alpha_max_radps2=4.0))
    g.apply(0.0, 0.0, t_s=0.0, gap_m=None)
    out = g.apply(0.3, 2.0, t_s=0.1, gap_m=None)
    assert out.v_mps == pytest.approx(0.05)
    assert out.omega_radps == pytest.approx(0.4)


def test_stops_outside_the_safety_distance() -> None:
    lim = GuardLimits(safety_distance_m=0.15, v_max_mps=0.3, a_max_mps2=0.5)
    g = SafetyGuard(lim)
    gap, v, t = 0.6, 0.3, 0.0
    g.reset(v_mps=0.3)
    for _ in range(400):  # a law that wants full speed into a standing robot ahead
        out = g.apply(0.3, 0.0, t_s=t, gap_m=gap)
        v = out.v_mps
        gap -= v * 0.02
        t += 0.02
    assert gap >= 0.15
    assert v < 1e-4
    # The robot ahead moves away: the guard lets the follower go again at once.
    out = g.apply(0.3, 0.0, t_s=t, gap_m=gap + 0.2)
    assert out.v_mps > 0.0


def test_stale_data_stops() -> None:
    g = SafetyGuard()
    out = g.apply(0.2, 0.5, t_s=0.0, gap_m=None, data_age_s=2.0)
    assert out.stale and out.v_mps == 0.0 and out.omega_radps == 0.0


def test_invalid_limits() -> None:
    with pytest.raises(ValueError):
        GuardLimits(v_max_mps=0.0)
