"""Tests for the convoy metrics on hand-made trajectories."""

from __future__ import annotations

import numpy as np
import pytest

from convoy_runtime.tools.sim.metrics import (
    CentreLine,
    circle_radius_m,
    gap_series_m,
    omega_total_variation,
    restart_delays_s,
    steady_circle_radius_m,
    time_gap_error_s,
    wall_contacts,
)

pytestmark = pytest.mark.timeout(20)


def test_cross_track_of_an_offset_line() -> None:
    ref = CentreLine(np.linspace(0, 10, 11), np.zeros(11))
    ct = ref.cross_track(np.linspace(1, 9, 50), np.full(50, 0.3))
    assert ct.rms_m == pytest.approx(0.3)
    assert ct.max_m == pytest.approx(0.3)
    assert ct.signed_mean_m == pytest.approx(0.3)  # left of travel is positive
    right = ref.cross_track(np.linspace(1, 9, 50), np.full(50, -0.2))
    assert right.signed_mean_m == pytest.approx(-0.2)


def test_signed_error_inside_a_left_turn_is_positive() -> None:
    a = np.linspace(0, np.pi, 200)
    ref = CentreLine(np.cos(a - np.pi / 2), 1 + np.sin(a - np.pi / 2))  # CCW circle r = 1
    b = np.linspace(0.2, 2.8, 40)
    ct = ref.cross_track(0.9 * np.cos(b - np.pi / 2), 1 + 0.9 * np.sin(b - np.pi / 2))
    assert ct.signed_mean_m == pytest.approx(0.1, abs=1e-3)


def test_time_gap_and_gap() -> None:
    t = np.arange(0, 20, 0.1)
    pred = CentreLine(t, np.zeros_like(t), t)  # predecessor at x = t
    follower_t = np.arange(5, 20, 0.1)
    follower_x = follower_t - 2.5  # 2.5 s behind
    err = time_gap_error_s(follower_t, follower_x, np.zeros_like(follower_x),
                           np.ones_like(follower_x), pred, 2.0)
    assert err == pytest.approx(0.5, abs=1e-6)
    assert gap_series_m(np.array([0.0]), np.array([0.0]), np.array([3.0]),
                        np.array([4.0]))[0] == 5.0


def test_omega_tv_and_restart() -> None:
    w = np.array([0.0, 0.1, 0.1, -0.1, 0.0])
    assert omega_total_variation(w, 2.0) == pytest.approx(0.2)
    t = np.arange(0, 10, 0.1)
    v_ref = np.where((t > 2) & (t < 5), 0.0, 0.2)
    v_own = np.where((t > 3) & (t < 6), 0.0, 0.2)
    assert restart_delays_s(t, v_ref, v_own) == [pytest.approx(1.0, abs=0.11)]


def test_circle_radius_and_walls() -> None:
    a = np.linspace(0, 4, 300)
    assert circle_radius_m(3 + 7 * np.cos(a), -1 + 7 * np.sin(a)) == pytest.approx(7.0)
    t = np.arange(0, 60, 0.1)
    w = np.where(t > 10, 0.2, 0.0)
    x = 5 * np.cos(0.2 * t)
    y = 5 * np.sin(0.2 * t)
    assert steady_circle_radius_m(t, x, y, w, 0.2) == pytest.approx(5.0)
    centre = CentreLine(np.linspace(0, 10, 101), np.zeros(101))
    y_walk = np.array([0.0, 0.1, 0.25, 0.25, 0.0, -0.25, 0.0])
    x_walk = np.linspace(1, 9, len(y_walk))
    assert wall_contacts(centre, x_walk, y_walk, width_m=0.6, robot_radius_m=0.1) == 2
