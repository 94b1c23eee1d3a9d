"""Tests for the log-odds occupancy grid."""

from __future__ import annotations

import math

import numpy as np
import pytest

from offboard.grid import UNKNOWN, GridError, GridMap

pytestmark = pytest.mark.timeout(60)


def _room_scan(
    pose: tuple[float, float, float], half_w_m: float, n: int = 720
) -> tuple[np.ndarray, np.ndarray]:
    """Ranges of a 360° scan inside the square room |x|, |y| <= half_w_m."""
    angles = np.linspace(-math.pi, math.pi, n, endpoint=False)
    world = angles + pose[2]
    c, s = np.cos(world), np.sin(world)
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, (half_w_m - pose[0]) / c, (-half_w_m - pose[0]) / c)
        ty = np.where(s > 0, (half_w_m - pose[1]) / s, (-half_w_m - pose[1]) / s)
    return np.minimum(np.abs(tx), np.abs(ty)), angles


def test_free_and_occupied_cells() -> None:
    grid = GridMap(resolution_m=0.05, initial_size_m=6.0)
    ranges, angles = _room_scan((0.0, 0.0, 0.0), 2.0)
    for _ in range(6):
        grid.integrate_ranges((0.0, 0.0, 0.0), ranges, angles, max_range_m=5.6)
    out = grid.export()
    assert out.data.dtype == np.int8
    assert out.resolution_m == 0.05

    def value(x: float, y: float) -> int:
        r, c = grid.world_to_cell((x, y))
        return int(out.data[r, c])

    assert value(0.5, 0.5) < 20  # crossed by many beams
    assert value(1.0, -1.2) < 20
    assert value(2.01, 0.3) > 80  # on the wall x = 2
    assert value(-0.7, -1.99) > 80
    assert value(2.8, 2.8) == UNKNOWN  # outside the room, never seen
    assert grid.occupied_mask()[
        grid.world_to_cell((2.01, 0.0))[0], grid.world_to_cell((2.01, 0.0))[1]
    ]


def test_grows_when_a_scan_leaves_the_bounds() -> None:
    grid = GridMap(resolution_m=0.1, initial_size_m=2.0, growth_margin_m=1.0)
    before_origin = grid.origin_xy_m
    grid.integrate_ranges((0.0, 0.0, 0.0), [1.0], [0.0], max_range_m=5.0)
    r, c = grid.world_to_cell((0.5, 0.0))
    free_value = grid.log_odds[r, c]
    assert free_value < 0
    # A beam to x = -6 forces growth to the left; earlier cells keep their values.
    grid.integrate_ranges((0.0, 0.0, 0.0), [6.0], [math.pi], max_range_m=10.0)
    assert grid.origin_xy_m[0] <= -7.0 + 1e-9
    assert grid.origin_xy_m[1] == pytest.approx(before_origin[1])
    r, c = grid.world_to_cell((0.5, 0.0))
    assert grid.log_odds[r, c] == pytest.approx(free_value)
    r, c = grid.world_to_cell((-6.0 + 0.01, 0.0))
    assert grid.log_odds[r, c] > 0
    assert grid.cell_to_world(grid.world_to_cell((-6.0 + 0.01, 0.0)))[0] == pytest.approx(
        -5.95, abs=1e-9
    )


def test_no_return_clears_without_marking() -> None:
    grid = GridMap(resolution_m=0.05, initial_size_m=4.0)
    grid.integrate_ranges((0.0, 0.0, 0.0), [81.0], [0.0], max_range_m=3.0, no_return=[True])
    assert not grid.occupied_mask().any()
    r, c = grid.world_to_cell((2.9, 0.0))
    assert grid.log_odds[r, c] < 0
    r, c = grid.world_to_cell((3.3, 0.0))
    assert not grid.known[r, c]


def test_log_odds_are_clamped() -> None:
    grid = GridMap(resolution_m=0.05, initial_size_m=4.0, l_max=2.0, l_min=-1.0)
    for _ in range(20):
        grid.integrate_ranges((0.0, 0.0, 0.0), [1.0], [0.0], max_range_m=5.0)
    assert grid.log_odds.max() == pytest.approx(2.0)
    assert grid.log_odds.min() == pytest.approx(-1.0)


def test_measures_wall_to_wall_distance() -> None:
    grid = GridMap(resolution_m=0.05, initial_size_m=8.0)
    half_w = 1.537  # a room 3.074 m wide, walls not on cell borders
    for pose in [(0.0, 0.0, 0.0), (0.4, -0.3, 0.7), (-0.5, 0.5, 2.0)]:
        ranges, angles = _room_scan(pose, half_w)
        grid.integrate_ranges(pose, ranges, angles, max_range_m=5.6)
    measured = grid.measure_distance_m((-2.5, 0.2), (2.5, 0.2))
    assert measured is not None
    assert measured == pytest.approx(2 * half_w, abs=0.05)
    # A segment that never meets a wall on one side has no distance.
    assert grid.measure_distance_m((0.0, 0.0), (0.5, 0.0)) is None


def test_rejects_bad_input() -> None:
    grid = GridMap()
    with pytest.raises(GridError):
        grid.integrate_scan((0.0, 0.0, math.nan), np.zeros((1, 2)))
    with pytest.raises(GridError):
        grid.integrate_scan((0.0, 0.0, 0.0), np.zeros((3,)))
    with pytest.raises(GridError):
        GridMap(resolution_m=0.0)
