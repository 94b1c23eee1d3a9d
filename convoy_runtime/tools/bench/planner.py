"""``convoy bench planner``: plan time on a 40 m × 40 m map at 5 cm with random obstacles."""

from __future__ import annotations

import time

import numpy as np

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


def run_planner_bench(*, seed: int = 0, n_plans: int = 20) -> dict[str, float | int]:
    """Plan between ``n_plans`` random start/goal pairs (at least 20 m apart) on one map.

    Each pair is planned twice: "cold" with a fresh planner, so the time includes building
    the cost field (distance transform, inflation) as every replan after a map update does,
    and "warm" with the cost field cached, as replans on an unchanged map do. Pairs whose
    start or goal lies inside an inflated obstacle are skipped and counted.

    Returns mean/p95/max plan time in milliseconds for both, and how many paths were found.
    """
    grid = make_obstacle_map(seed=seed)
    warm_planner = Planner(PlannerConfig())
    rng = np.random.default_rng(seed + 1)
    cold_ms: list[float] = []
    warm_ms: list[float] = []
    found = 0
    blocked = 0
    size_m = grid.shape[0] * grid.resolution_m
    while len(cold_ms) < n_plans:
        start, goal = rng.uniform(1.0, size_m - 1.0, size=(2, 2))
        if np.hypot(*(goal - start)) < 20.0:
            continue
        t0 = time.perf_counter()
        result = Planner(PlannerConfig()).plan(grid, start, goal)
        elapsed_ms = (time.perf_counter() - t0) * 1e3
        if result.status in (PlanStatus.START_BLOCKED, PlanStatus.GOAL_BLOCKED):
            blocked += 1
            continue
        cold_ms.append(elapsed_ms)
        found += result.ok
        warm_planner.plan(grid, start, goal)  # fills the cache if this is the first pair
        t0 = time.perf_counter()
        warm_planner.plan(grid, start, goal)
        warm_ms.append((time.perf_counter() - t0) * 1e3)
    figures: dict[str, float | int] = {
        "map_cells": int(grid.data.size),
        "resolution_m": grid.resolution_m,
        "plans": len(cold_ms),
        "paths_found": found,
        "skipped_blocked_endpoints": blocked,
    }
    for name, samples in (("plan_ms", cold_ms), ("warm_plan_ms", warm_ms)):
        t = np.asarray(samples)
        figures[f"{name}_mean"] = round(float(t.mean()), 2)
        figures[f"{name}_p95"] = round(float(np.percentile(t, 95)), 2)
        figures[f"{name}_max"] = round(float(t.max()), 2)
    return figures
