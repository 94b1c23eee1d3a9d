"""Tests for the grid planner."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from convoy_runtime.tools.bench.planner import make_obstacle_map, run_planner_bench
from offboard.grid import GridExport, GridMap
from offboard.planner import (
    Planner,
    PlannerConfig,
    PlanStatus,
    _capped_squared_distance,
    is_path_blocked,
)

pytestmark = pytest.mark.timeout(60)

RES = 0.05


def _maze() -> GridExport:
    """10 m × 10 m, two walls with gaps at opposite ends: the path must zig-zag."""
    n = 200
    data = np.zeros((n, n), dtype=np.int8)
    data[:2, :] = data[-2:, :] = data[:, :2] = data[:, -2:] = 100
    data[60:63, :160] = 100  # wall at y = 3 m, gap on the right (x > 8 m)
    data[130:133, 40:] = 100  # wall at y = 6.5 m, gap on the left (x < 2 m)
    return GridExport(data=data, origin_xy_m=(0.0, 0.0), resolution_m=RES)


def _clearance_along(path: np.ndarray, grid: GridExport) -> float:
    occ = np.argwhere(grid.data >= 65)
    occ_xy = (occ[:, ::-1] + 0.5) * grid.resolution_m + np.asarray(grid.origin_xy_m)
    seg = np.diff(path, axis=0)
    samples = np.concatenate(
        [
            path[i] + seg[i] * t[:, None]
            for i in range(len(seg))
            for t in [np.linspace(0, 1, max(2, int(np.hypot(*seg[i]) / 0.01)))]
        ]
    )
    d = np.min(np.hypot(*(samples[:, None, :] - occ_xy[None, ::7, :]).transpose(2, 0, 1)), 1)
    return float(d.min())


def test_maze_path_found_and_clear_of_inflated_obstacles() -> None:
    grid = _maze()
    cfg = PlannerConfig(robot_radius_m=0.15, inflation_margin_m=0.05)
    result = Planner(cfg).plan(grid, (1.0, 1.0), (1.0, 9.0))
    assert result.status is PlanStatus.OK, result.reason
    path = result.path_xy_m
    assert np.allclose(path[0], (1.0, 1.0)) and np.allclose(path[-1], (1.0, 9.0))
    # It has to go through the right gap, then the left one.
    assert path[:, 0].max() > 8.0
    assert result.length_m > 14.0
    # Every point of the polyline keeps the robot radius plus most of the margin clear.
    assert _clearance_along(path, grid) > cfg.inflation_radius_m - 1.5 * RES
    assert not is_path_blocked(path, grid, clearance_m=cfg.robot_radius_m)


def test_unknown_space_is_free() -> None:
    grid = _maze()
    data = grid.data.copy()
    data[70:120, :] = -1  # a band of unknown between the walls
    unknown = GridExport(data=data, origin_xy_m=grid.origin_xy_m, resolution_m=RES)
    result = Planner().plan(unknown, (9.0, 5.0), (1.0, 5.0))
    assert result.ok, result.reason
    assert result.length_m == pytest.approx(8.0, abs=0.3)  # straight across the unknown
    # A goal outside the map is unknown space too: reachable.
    beyond = GridExport(data=np.zeros((40, 40), np.int8), origin_xy_m=(0.0, 0.0), resolution_m=RES)
    assert Planner().plan(beyond, (1.0, 1.0), (5.0, -3.0)).ok


def test_blocked_goal_and_start_report_reasons() -> None:
    grid = _maze()
    planner = Planner(PlannerConfig(robot_radius_m=0.15, inflation_margin_m=0.05))
    goal = planner.plan(grid, (1.0, 1.0), (5.0, 3.08))  # on the wall
    assert goal.status is PlanStatus.GOAL_BLOCKED
    assert "goal" in goal.reason and "inflation" in goal.reason
    near = planner.plan(grid, (1.0, 1.0), (5.0, 3.3))  # 0.15 m from the wall: in inflation
    assert near.status is PlanStatus.GOAL_BLOCKED
    start = planner.plan(grid, (5.0, 3.05), (1.0, 1.0))
    assert start.status is PlanStatus.START_BLOCKED
    assert "robot radius" in start.reason
    assert start.path_xy_m.shape == (0, 2)


def test_start_inside_inflation_may_leave_it() -> None:
    grid = _maze()
    planner = Planner(PlannerConfig(robot_radius_m=0.15, inflation_margin_m=0.1))
    result = planner.plan(grid, (5.0, 3.35), (5.0, 1.5))  # 0.2 m from the wall
    assert result.ok, result.reason


def test_no_path_when_enclosed() -> None:
    data = np.zeros((100, 100), dtype=np.int8)
    data[40:60, 40] = data[40:60, 59] = data[40, 40:60] = data[59, 40:60] = 100
    grid = GridExport(data=data, origin_xy_m=(0.0, 0.0), resolution_m=RES)
    result = Planner().plan(grid, (1.0, 1.0), (2.5, 2.5))
    assert result.status is PlanStatus.NO_PATH
    assert "no path" in result.reason


def test_is_path_blocked_detects_new_obstacle_ahead() -> None:
    grid = _maze()
    result = Planner().plan(grid, (1.0, 1.0), (9.0, 1.0))
    assert result.ok
    assert not is_path_blocked(result.path_xy_m, grid)
    data = grid.data.copy()
    data[18:23, 98:103] = 100  # a box on the straight path at (5, 1)
    blocked = GridExport(data=data, origin_xy_m=grid.origin_xy_m, resolution_m=RES)
    assert is_path_blocked(result.path_xy_m, blocked)
    assert not is_path_blocked(result.path_xy_m, blocked, lookahead_m=2.0)
    replanned = Planner().plan(blocked, (1.0, 1.0), (9.0, 1.0))
    assert replanned.ok and not is_path_blocked(replanned.path_xy_m, blocked)


def test_plans_on_occupancy_grid_directly() -> None:
    grid = GridMap(resolution_m=RES, initial_size_m=6.0)
    angles = np.linspace(-np.pi, np.pi, 360, endpoint=False)
    ranges = np.full(360, 10.0)
    ranges[np.abs(angles) < 0.2] = 1.5  # an obstacle 1.5 m ahead
    for _ in range(3):
        grid.integrate_ranges((0.0, 0.0, 0.0), ranges, angles, max_range_m=2.5)
    result = Planner().plan(grid, (0.0, 0.0), (2.5, 0.0))
    assert result.ok, result.reason
    assert np.abs(result.path_xy_m[:, 1]).max() > 0.2  # goes around the obstacle


def test_planner_bench_plans_on_a_40m_map() -> None:
    grid = make_obstacle_map(seed=3)
    assert grid.shape == (800, 800)
    figures = run_planner_bench(seed=0, n_plans=5)
    assert figures["paths_found"] >= 4
    # The plan time (target 100 ms) is a figure of `convoy bench planner`, not a test bound.
    assert 0 < figures["plan_ms_mean"] <= figures["plan_ms_max"]


@pytest.mark.parametrize("shape", [(40, 40), (41, 39), (7, 13)])
def test_coarse_grid_is_the_block_any_and_farthest(shape: tuple[int, int]) -> None:
    rng = np.random.default_rng(sum(shape))
    passable = rng.random(shape) < 0.3
    dist2 = rng.integers(0, 300, size=shape).astype(np.int16)
    f = 4
    coarse_pass, coarse_d2 = Planner._coarsen(passable, dist2, f)
    rows, cols = -(-shape[0] // f), -(-shape[1] // f)
    assert coarse_pass.shape == coarse_d2.shape == (rows, cols)
    for r in range(rows):
        for c in range(cols):
            block = (slice(r * f, (r + 1) * f), slice(c * f, (c + 1) * f))
            assert coarse_pass[r, c] == passable[block].any()
            # The farthest cell from obstacles is the cheapest: the block's cost is its.
            assert coarse_d2[r, c] == dist2[block].max()


@pytest.mark.parametrize("shape", [(60, 80), (1, 50), (50, 1), (13, 9)])
def test_capped_distance_is_exact_within_the_cap(shape: tuple[int, int]) -> None:
    rng = np.random.default_rng(shape[0] * 100 + shape[1])
    occupied = rng.random(shape) < 0.02
    occupied.flat[rng.integers(0, occupied.size)] = True
    cap = 7
    d2 = _capped_squared_distance(occupied, cap)
    exact2 = ndimage.distance_transform_edt(~occupied) ** 2
    near = exact2 <= cap * cap
    np.testing.assert_array_equal(d2[near], np.rint(exact2[near]).astype(int))
    assert (d2[~near] > cap * cap).all()


def test_coarse_to_fine_path_costs_about_what_the_full_search_costs() -> None:
    grid = make_obstacle_map(seed=2, size_m=12.0)
    fine = Planner(PlannerConfig(coarse_factor=1, shortcut=False))
    fast = Planner(PlannerConfig(shortcut=False))
    rng = np.random.default_rng(5)
    compared = 0
    while compared < 5:
        start, goal = rng.uniform(0.5, 11.5, size=(2, 2))
        a, b = fine.plan(grid, start, goal), fast.plan(grid, start, goal)
        if not a.ok:
            continue
        assert b.ok, b.reason
        # The full search is optimal; the corridor may miss a little, never much.
        assert b.length_m <= 1.1 * a.length_m + 0.2
        assert _clearance_along(b.path_xy_m, grid) > PlannerConfig().inflation_radius_m - RES
        compared += 1


def test_a_rebuilt_grid_is_planned_on_not_the_cached_one() -> None:
    grid = _maze()
    planner = Planner(PlannerConfig(robot_radius_m=0.15, inflation_margin_m=0.05))
    first = planner.plan(grid, (1.0, 1.0), (1.0, 9.0))
    assert first.ok and first.path_xy_m[:, 0].max() > 8.0
    # After a loop closure the same walls are rebuilt 0.5 m further up, the gaps swapped.
    rebuilt = np.zeros_like(grid.data)
    rebuilt[:2, :] = rebuilt[-2:, :] = rebuilt[:, :2] = rebuilt[:, -2:] = 100
    rebuilt[70:73, 40:] = 100
    rebuilt[140:143, :160] = 100
    moved = GridExport(data=rebuilt, origin_xy_m=grid.origin_xy_m, resolution_m=RES)
    second = planner.plan(moved, (1.0, 1.0), (1.0, 9.0))
    assert second.ok, second.reason
    assert _clearance_along(second.path_xy_m, moved) > 0.2 - 1.5 * RES
    assert not is_path_blocked(second.path_xy_m, moved, clearance_m=0.15)
    assert is_path_blocked(first.path_xy_m, moved, clearance_m=0.15)
