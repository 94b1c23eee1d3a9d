"""``convoy bench planner``: plan time on a 40 m × 40 m map at 5 cm with random obstacles."""

from __future__ import annotations

import time

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from offboard.grid import GridExport
from offboard.planner import Planner, PlannerConfig, PlanStatus

__all__ = ["make_obstacle_map", "run_planner_bench"]


def make_obstacle_map(
    *,
    seed: int = 0,
    size_m: float = 40.0,
    resolution_m: float = 0.05,
    n_boxes: int = 120,
    n_walls: int = 16,
) -> GridExport:
    """A square map: border walls, random boxes (0.2–1.5 m) and random wall segments (2–10 m),
    with a quarter of the cells left unknown (which the planner treats as free)."""
    rng = np.random.default_rng(seed)
    n = round(size_m / resolution_m)
    data = np.zeros((n, n), dtype=np.int8)
    data[rng.random((n, n)) < 0.25] = -1
    data[:2, :] = data[-2:, :] = data[:, :2] = data[:, -2:] = 100
    for _ in range(n_boxes):
        w, h = (rng.uniform(0.2, 1.5, size=2) / resolution_m).astype(int)
        r, c = rng.integers(0, n - max(w, h), size=2)
        data[r : r + h, c : c + w] = 100
    for _ in range(n_walls):
        length = int(rng.uniform(2.0, 10.0) / resolution_m)
        r, c = rng.integers(0, n - length, size=2)
        if rng.random() < 0.5:
            data[r : r + 3, c : c + length] = 100
        else:
            data[r : r + length, c : c + 3] = 100
    return GridExport(data=data, origin_xy_m=(0.0, 0.0), resolution_m=resolution_m)


def _path_clearance_m(path_xy: NDArray[np.float64], clearance: NDArray[np.float64],
                      grid: GridExport) -> NDArray[np.float64]:
    """Clearance (m) at points every quarter cell along ``path_xy``, from an exact EDT."""
    seg = np.diff(path_xy, axis=0)
    dist = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
    t = np.arange(0.0, dist[-1], grid.resolution_m / 4)
    xy = np.column_stack([np.interp(t, dist, path_xy[:, 0]), np.interp(t, dist, path_xy[:, 1])])
    col = np.floor((xy[:, 0] - grid.origin_xy_m[0]) / grid.resolution_m).astype(int)
    row = np.floor((xy[:, 1] - grid.origin_xy_m[1]) / grid.resolution_m).astype(int)
    return clearance[row, col]


def run_planner_bench(*, seed: int = 0, n_plans: int = 20) -> dict[str, float | int]:
    """Plan between ``n_plans`` random start/goal pairs (at least 20 m apart) on one map.

    Each pair is planned three times: "cold" with a fresh planner, so the time includes
    building the cost field (distance transform, inflation) as every replan after a map
    update does; "warm" with the cost field cached, as replans on an unchanged map do; and
    "rebuilt" with a planner whose cache holds the map while the map it is given has every
    obstacle moved by one cell, as after a loop closure rebuilt the grid. Pairs whose start
    or goal lies inside an inflated obstacle are skipped and counted.

    Returns mean/p95/max plan time in milliseconds for each (and the cold plans' CPU time,
    which a machine shared with other work inflates less than wall time), how many paths
    were found, and the paths' quality: mean length, and the clearance along them (mean,
    and the minimum over all paths) measured with an exact distance transform of the map,
    independent of the planner's own.
    """
    grid = make_obstacle_map(seed=seed)
    occupied = grid.data >= PlannerConfig().occupied_threshold
    exact_clearance = ndimage.distance_transform_edt(~occupied) * grid.resolution_m
    moved = GridExport(data=np.roll(grid.data, (1, 1), axis=(0, 1)),
                       origin_xy_m=grid.origin_xy_m, resolution_m=grid.resolution_m)
    warm_planner = Planner(PlannerConfig())
    rng = np.random.default_rng(seed + 1)
    cold_ms: list[float] = []
    cold_cpu_ms: list[float] = []
    warm_ms: list[float] = []
    rebuilt_ms: list[float] = []
    lengths: list[float] = []
    clearances: list[NDArray[np.float64]] = []
    found = 0
    blocked = 0
    size_m = grid.shape[0] * grid.resolution_m
    while len(cold_ms) < n_plans:
        start, goal = rng.uniform(1.0, size_m - 1.0, size=(2, 2))
        if np.hypot(*(goal - start)) < 20.0:
            continue
        t0, c0 = time.perf_counter(), time.process_time()
        result = Planner(PlannerConfig()).plan(grid, start, goal)
        elapsed_ms = (time.perf_counter() - t0) * 1e3
        cpu_ms = (time.process_time() - c0) * 1e3
        if result.status in (PlanStatus.START_BLOCKED, PlanStatus.GOAL_BLOCKED):
            blocked += 1
            continue
        cold_ms.append(elapsed_ms)
        cold_cpu_ms.append(cpu_ms)
        found += result.ok
        if result.ok:
            lengths.append(result.length_m)
            clearances.append(_path_clearance_m(result.path_xy_m, exact_clearance, grid))
        warm_planner.plan(grid, start, goal)  # fills the cache if this is the first pair
        t0 = time.perf_counter()
        warm_planner.plan(grid, start, goal)
        warm_ms.append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        warm_planner.plan(moved, start, goal)
        rebuilt_ms.append((time.perf_counter() - t0) * 1e3)
        warm_planner.plan(grid, start, goal)  # back to the cached map for the next pair
    figures: dict[str, float | int] = {
        "map_cells": int(grid.data.size),
        "resolution_m": grid.resolution_m,
        "plans": len(cold_ms),
        "paths_found": found,
        "skipped_blocked_endpoints": blocked,
    }
    for name, samples in (("plan_ms", cold_ms), ("plan_cpu_ms", cold_cpu_ms),
                          ("warm_plan_ms", warm_ms),
                          ("rebuilt_plan_ms", rebuilt_ms)):
        t = np.asarray(samples)
        figures[f"{name}_mean"] = round(float(t.mean()), 2)
        figures[f"{name}_p95"] = round(float(np.percentile(t, 95)), 2)
        figures[f"{name}_max"] = round(float(t.max()), 2)
    if lengths:
        along = np.concatenate(clearances)
        figures["path_length_m_mean"] = round(float(np.mean(lengths)), 3)
        figures["path_clearance_m_mean"] = round(float(along.mean()), 3)
        figures["path_clearance_m_min"] = round(float(along.min()), 3)
    return figures
