"""Tests for the predecessor pose history."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from convoy_runtime.engine.control.history import Coverage, PoseHistory, wrap_angle

pytestmark = pytest.mark.timeout(20)


def _line(h: PoseHistory, n: int, v: float = 1.0, dt: float = 0.1) -> None:
    for k in range(n):
        h.add(k * dt, v * k * dt, 0.0, 0.0, v, 0.0)


def test_interpolates_inside_and_flags_outside() -> None:
    h = PoseHistory(max_extrapolation_s=0.2)
    _line(h, 11)
    mid = h.at(0.55)
    assert mid.coverage is Coverage.INSIDE
    assert mid.x_m == pytest.approx(0.55)
    before = h.at(-1.0)
    assert before.coverage is Coverage.BEFORE and before.x_m == 0.0
    after = h.at(5.0)
    assert after.coverage is Coverage.AFTER
    assert after.x_m == pytest.approx(1.0 + 0.2)  # extrapolation stops at the bound
    assert PoseHistory().at(1.0).coverage is Coverage.EMPTY


def test_yaw_interpolates_along_the_shortest_arc() -> None:
    h = PoseHistory()
    h.add(0.0, 0.0, 0.0, math.pi - 0.1)
    h.add(1.0, 0.0, 0.0, -math.pi + 0.1)
    assert abs(wrap_angle(h.at(0.5).yaw_rad - math.pi)) < 1e-9


def test_out_of_order_and_duplicates() -> None:
    h = PoseHistory()
    for t in (0.0, 0.2, 0.1, 0.3):
        assert h.add(t, t, 0.0, 0.0, 1.0, 0.0)
    assert not h.add(0.2, 5.0, 5.0, 0.0)
    assert len(h) == 4
    assert h.at(0.15).x_m == pytest.approx(0.15)
    assert h.distance_at(0.3) == pytest.approx(0.3)
    assert not h.add(float("nan"), 0.0, 0.0, 0.0)


def test_bounds_by_duration_and_count() -> None:
    h = PoseHistory(max_duration_s=1.0, max_samples=1000)
    _line(h, 2000, dt=0.01)
    assert h.newest_t_s is not None and h.oldest_t_s is not None
    assert h.newest_t_s - h.oldest_t_s <= 1.0 + 1e-9
    h2 = PoseHistory(max_duration_s=100.0, max_samples=50)
    _line(h2, 200)
    assert len(h2) == 50
    assert h2.at(h2.newest_t_s).x_m == pytest.approx(19.9)


def test_distance_and_moving_time_lookups() -> None:
    h = PoseHistory(moving_speed_mps=0.02)
    # 1 s at 1 m/s, 2 s stopped, 1 s at 1 m/s; the speed steps between samples, so the
    # integrated distance is off by up to one sample interval at each step.
    for k in range(41):
        t = k * 0.1
        if t <= 1.0:
            x, v = t, 1.0
        elif t < 3.0:
            x, v = 1.0, 0.0
        else:
            x, v = 1.0 + (t - 3.0), 1.0
        h.add(t, x, 0.0, 0.0, v, 0.0)
    assert h.at_distance(1.5).x_m == pytest.approx(1.5, abs=0.11)
    assert h.arc_length_m() == pytest.approx(2.0, abs=0.11)
    # Moving time does not advance while stopped.
    assert h.moving_time_at(2.5) == pytest.approx(h.moving_time_at(1.5), abs=1e-9)
    assert h.moving_time_at(4.0) == pytest.approx(2.1, abs=0.11)
    v_mean, w_mean = h.mean_rates(0.2, 0.8)
    assert v_mean == pytest.approx(1.0) and w_mean == 0.0


@given(st.lists(st.floats(0.0, 100.0, allow_nan=False), min_size=2, max_size=60))
def test_any_insertion_order_keeps_time_sorted(stamps: list[float]) -> None:
    h = PoseHistory(max_duration_s=1000.0)
    for t in stamps:
        h.add(t, t, 2.0 * t, 0.0, 1.0, 0.0)
    ts = h._t[h._head :]
    assert ts == sorted(ts)
    lo, hi = ts[0], ts[-1]
    probe = 0.5 * (lo + hi)
    assert h.at(probe).x_m == pytest.approx(probe, abs=1e-6)
    assert h.at(probe).y_m == pytest.approx(2.0 * probe, abs=1e-6)


def _arc(h: PoseHistory, n: int, *, noise_m: float = 0.0, seed: int = 0) -> None:
    """A straight run into a 50 m circle at 5 m/s, 50 Hz, optional position noise."""
    import random

    rnd = random.Random(seed)
    for k in range(n):
        t = k * 0.02
        if t < 10.0:
            x, y, yaw, w = 5.0 * t, 0.0, 0.0, 0.0
        else:
            a = 0.1 * (t - 10.0)
            x, y, yaw, w = 50.0 + 50.0 * math.sin(a), 50.0 * (1.0 - math.cos(a)), a, 0.1
        h.add(t, x + rnd.gauss(0.0, noise_m), y + rnd.gauss(0.0, noise_m), yaw, 5.0, w)


def test_smoothed_path_keeps_arcs_and_curvature() -> None:
    h = PoseHistory(smooth_half_window_s=0.4, max_duration_s=100.0, max_samples=10_000)
    _arc(h, 1500)
    for t in (5.0, 9.9, 10.0, 10.3, 20.0):
        p = h.smoothed_at(t)
        r = h.at(t)
        assert math.hypot(p.x_m - r.x_m, p.y_m - r.y_m) < 2e-3
        assert abs(wrap_angle(p.yaw_rad - r.yaw_rad)) < 0.01
    assert h.smoothed_at(5.0).curvature_per_m == pytest.approx(0.0, abs=1e-9)
    assert h.smoothed_at(20.0).curvature_per_m == pytest.approx(0.02, rel=0.01)
    # The newest 0.4 s are not smoothed yet: a lookup there reads the newest smoothed sample.
    assert h.smoothed_at(29.98).coverage is Coverage.AFTER


def test_smoothing_attenuates_broadcast_noise() -> None:
    smooth = PoseHistory(smooth_half_window_s=0.4, max_duration_s=100.0, max_samples=10_000)
    raw = PoseHistory(max_duration_s=100.0, max_samples=10_000)
    _arc(smooth, 1500, noise_m=0.01, seed=3)
    _arc(raw, 1500, noise_m=0.01, seed=3)
    truth = PoseHistory(max_duration_s=100.0, max_samples=10_000)
    _arc(truth, 1500)

    def rms(h: PoseHistory) -> float:
        errs = []
        for k in range(100, 1400):
            p, q = h.smoothed_at(k * 0.02), truth.at(k * 0.02)
            errs.append((p.x_m - q.x_m) ** 2 + (p.y_m - q.y_m) ** 2)
        return math.sqrt(sum(errs) / len(errs))

    assert rms(raw) == pytest.approx(0.01 * math.sqrt(2.0), rel=0.1)
    assert rms(smooth) < rms(raw) / 2.5


def test_sliding_sums_match_a_fresh_fit_after_an_out_of_order_sample() -> None:
    a = PoseHistory(smooth_half_window_s=0.2, max_duration_s=100.0, max_samples=10_000)
    b = PoseHistory(smooth_half_window_s=0.2, max_duration_s=100.0, max_samples=10_000)
    samples = [(k * 0.02, 0.1 * k + 0.01 * math.sin(k), 0.002 * k * k, 0.0, 5.0, 0.0)
               for k in range(1200)]
    for s in samples:
        a.add(*s)
    late = samples.pop(1190)
    for s in samples:
        b.add(*s)
    assert b.add(*late)
    for t in (2.0, 23.5, 23.7):
        pa, pb = a.smoothed_at(t), b.smoothed_at(t)
        assert pa.x_m == pytest.approx(pb.x_m, abs=1e-9)
        assert pa.y_m == pytest.approx(pb.y_m, abs=1e-9)
        assert pa.yaw_rad == pytest.approx(pb.yaw_rad, abs=1e-9)


@pytest.mark.parametrize("half_window_s", [0.0, 0.4])
def test_curvature_and_mean_speed_read_what_the_full_lookups_read(half_window_s: float) -> None:
    # The law reads only the curvature of some path points and only the mean speed of some
    # windows: those shortcuts must give exactly the values of the full lookups, everywhere
    # (before, inside, after the smoothed span; a collapsed window; a non-constant speed).
    h = PoseHistory(smooth_half_window_s=half_window_s, max_duration_s=100.0,
                    max_samples=10_000)
    assert h.curvature_at(1.0) == h.smoothed_at(1.0).curvature_per_m == 0.0
    assert h.mean_speed(0.0, 1.0) == h.mean_rates(0.0, 1.0)[0] == 0.0
    for k in range(800):
        t = k * 0.02
        v = 2.0 + math.sin(0.7 * t)
        a = 0.1 * t
        h.add(t, 30.0 * math.sin(a), 30.0 * (1.0 - math.cos(a)), a, v, 0.3 * math.cos(t))
    probes = [-1.0, 0.0, 0.013, 3.3, 7.77, 15.5, 15.9, 15.98, 16.05, 17.0]
    for t in probes:
        assert h.curvature_at(t) == h.smoothed_at(t).curvature_per_m
        for span in (0.0, 1e-7, 0.4, 2.0):
            assert h.mean_speed(t - span, t + span) == h.mean_rates(t - span, t + span)[0]
    assert h.curvature_at(7.77) != 0.0 and h.mean_speed(7.0, 8.0) > 1.0
