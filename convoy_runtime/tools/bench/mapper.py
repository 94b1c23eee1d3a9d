"""``convoy bench mapper --log``: replay a CARMEN log through the mapper with noisy odometry.

The log's poses are a SLAM-corrected reference, not ground truth. Odometry is the reference
relative motion per scan step, corrupted with seeded Gaussian noise (in the step's own
frame): the forward component scaled by ``1 + N(0, forward_scale_sigma)``, the lateral one
offset by ``N(0, lateral_sigma_frac · step + lateral_sigma_m)``, the heading change scaled by
``1 + N(0, heading_scale_sigma)`` plus ``N(0, heading_sigma_rad)``. The mapper (and the
occupancy grid it feeds) gets these and the scans; its poses and the odometry alone are
scored against the reference with the relative pose error at 1 m and 5 m of travel and the
final drift.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from offboard.carmen import CarmenFormatError, read_scans
from offboard.grid import GridMap
from offboard.mapper import Mapper, MapperConfig, scan_to_points_xy
from offboard.metrics import (
    absolute_trajectory_error_m,
    final_drift_m,
    relative_pose_error,
    se2_between,
    se2_compose,
    travelled_distance_m,
)
from offboard.pose_graph import PoseGraphConfig, PoseGraphMapper

__all__ = ["OdometryNoise", "log_mapper_config", "noisy_odometry", "run_mapper_bench_all", "run_mapper_bench_log"]

FloatArray = NDArray[np.float64]

#: The mapper and the grid ignore returns beyond this in the logs (their lasers reach 80 m).
LOG_MAX_RANGE_M = 20.0


def log_mapper_config() -> MapperConfig:
    """Mapper parameters for the 180° SICK logs (1° or 0.5° beams, returns up to 80 m).

    Points beyond 20 m are dropped (sparse and grazing, they cost accuracy on both logs), and
    the adaptive threshold turns rotation errors into metres at 5 m, the logs' typical range
    (median ~2 m, 90 % under ~5.8 m), not at the cut-off, which would inflate it to
    0.4–0.7 m and let outliers pull the fine registration.
    """
    return MapperConfig.for_max_range(LOG_MAX_RANGE_M, threshold_range_m=5.0)


@dataclass(frozen=True)
class OdometryNoise:
    """The odometry noise model (see the module docstring); every σ 0 is exact odometry."""

    forward_scale_sigma: float = 0.05
    lateral_sigma_frac: float = 0.02
    lateral_sigma_m: float = 0.005
    heading_scale_sigma: float = 0.05
    heading_sigma_rad: float = 0.01


def noisy_odometry(
    reference: FloatArray, *, seed: int = 0, noise: OdometryNoise | None = None
) -> FloatArray:
    """Integrate the reference's per-step relative motion corrupted with seeded noise
    (default :class:`OdometryNoise`).

    Returns ``(N, 3)`` odometry poses starting at the first reference pose.
    """
    n = noise or OdometryNoise()
    rng = np.random.default_rng(seed)
    steps = se2_between(reference[:-1], reference[1:])
    odom = np.empty_like(reference)
    odom[0] = reference[0]
    for k, (dx, dy, dyaw) in enumerate(steps):
        length = float(np.hypot(dx, dy))
        # One draw per term per step, in this order, so a seed names one noise sequence.
        forward = dx * (1.0 + rng.normal(0.0, n.forward_scale_sigma))
        lateral = dy + rng.normal(0.0, n.lateral_sigma_frac * length + n.lateral_sigma_m)
        turn = dyaw * (1.0 + rng.normal(0.0, n.heading_scale_sigma)) + rng.normal(
            0.0, n.heading_sigma_rad
        )
        odom[k + 1] = se2_compose(odom[k], np.array([forward, lateral, turn]))
    return odom


def _scores(estimate: FloatArray, reference: FloatArray, prefix: str) -> dict[str, float]:
    r1 = relative_pose_error(estimate, reference, delta_m=1.0)
    r5 = relative_pose_error(estimate, reference, delta_m=5.0)
    return {
        f"{prefix}rpe_trans_1m_m": round(r1.trans_m, 4),
        f"{prefix}rpe_rot_1m_rad": round(r1.rot_rad, 5),
        f"{prefix}rpe_trans_5m_m": round(r5.trans_m, 4),
        f"{prefix}drift_m": round(final_drift_m(estimate, reference), 4),
        f"{prefix}ate_m": round(absolute_trajectory_error_m(estimate, reference), 4),
    }


def run_mapper_bench_log(
    log_path: str | Path,
    *,
    seed: int = 0,
    noise: OdometryNoise | None = None,
    max_scans: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    config: MapperConfig | None = None,
    grid_resolution_m: float = 0.05,
    loop_closure: bool = True,
    graph: PoseGraphConfig | None = None,
) -> dict[str, object]:
    """Replay ``log_path`` through mapper and grid; return the figures issue 5 asks for.

    Args:
        log_path: a CARMEN log with ``FLASER`` lines (plain or gzip).
        seed, noise: the odometry noise's seed and model (default :class:`OdometryNoise`).
        max_scans: stop after this many scans.
        progress: called as ``progress(done, total)`` every 100 scans and at the end.
        config: mapper parameters; default :func:`log_mapper_config`.
        grid_resolution_m: occupancy grid cell size.
        loop_closure: map with the pose graph and loop closures
            (:class:`~offboard.pose_graph.PoseGraphMapper`); False runs the front end alone,
            as the mapper did before it had a back end.
        graph: pose graph parameters (default :class:`~offboard.pose_graph.PoseGraphConfig`).

    With loop closure the poses scored are the final ones (every scan re-placed at the end
    between its optimised keyframe and the next,
    :meth:`~offboard.pose_graph.PoseGraphMapper.bridged_scan_poses`), and the grid is built
    from them once at the end, inside the timed part (one ray trace per scan either way, as the front end alone does online).

    Returns a JSON-ready dict: ``scans``, ``travel_m``, ``scans_per_s`` (mapper, graph and
    grid, amortised; ``scans_per_cpu_s`` the same per second of this process's CPU time,
    which a shared machine inflates less), ``rpe_trans_1m_m``, ``rpe_rot_1m_rad``, ``rpe_trans_5m_m``,
    ``drift_m``, ``ate_m`` (RMSE after SE(2) alignment), the same five prefixed ``odom_`` for
    odometry alone, ``keyframes``, ``loops_found`` / ``loops_accepted`` / ``loops_rejected``,
    and the grid's size.

    Raises:
        offboard.carmen.CarmenFormatError: the log cannot be read or has no scans.
    """
    # Malformed lines are skipped and counted, so one bad line does not void a long replay.
    scans, reader = read_scans(log_path, max_scans=max_scans, skip_malformed=True)
    if len(scans) < 2:
        raise CarmenFormatError("fewer than two FLASER scans", path=str(log_path), line_no=0)
    reference = np.array([s.pose_xyyaw for s in scans], dtype=np.float64)
    odom = noisy_odometry(reference, seed=seed, noise=noise)
    cfg = config or log_mapper_config()
    mapper: Mapper | PoseGraphMapper = (
        PoseGraphMapper(cfg, graph) if loop_closure else Mapper(cfg)
    )

    def new_grid() -> GridMap:
        return GridMap(
            resolution_m=grid_resolution_m,
            center_xy_m=(float(reference[0, 0]), float(reference[0, 1])),
            max_free_range_m=cfg.max_range_m,
        )

    grid = new_grid()
    # Polar → Cartesian is the scanner driver's job, outside the timed loop.
    polar = [
        (np.asarray(s.ranges_m), np.asarray(s.angles_rad), np.asarray(s.no_return)) for s in scans
    ]
    points = [
        scan_to_points_xy(r[~nr], a[~nr], min_range_m=cfg.min_range_m, max_range_m=cfg.max_range_m)
        for r, a, nr in polar
    ]
    estimate = np.empty_like(reference)
    keyframe_of = np.zeros(len(scans), dtype=np.int64)
    total = len(scans)
    t0, c0 = time.perf_counter(), time.process_time()
    for k, scan in enumerate(scans):
        result = mapper.process(points[k], odom[k], scan.stamp_s)
        estimate[k] = result.pose_xyyaw
        if isinstance(mapper, PoseGraphMapper):
            # The grid is built once, from the final poses, below.
            keyframe_of[k] = len(mapper.keyframes) - 1
            if progress is not None and ((k + 1) % 100 == 0 or k + 1 == total):
                progress(k + 1, total)
            continue
        r, a, nr = polar[k]
        grid.integrate_ranges(
            result.pose_xyyaw,
            r,
            a,
            max_range_m=cfg.max_range_m,
            min_range_m=cfg.min_range_m,
            no_return=nr,
        )
        if progress is not None and ((k + 1) % 100 == 0 or k + 1 == total):
            progress(k + 1, total)
    if isinstance(mapper, PoseGraphMapper):
        # The final map: every scan on its optimised keyframe, bridged to the next by the
        # odometry; the grid rebuilt from them.
        mapper.flush()
        estimate = mapper.bridged_scan_poses(keyframe_of, odom)
        grid = new_grid()
        for k in range(total):
            r, a, nr = polar[k]
            grid.integrate_ranges(estimate[k], r, a, max_range_m=cfg.max_range_m,
                                  min_range_m=cfg.min_range_m, no_return=nr)
    elapsed_s = time.perf_counter() - t0
    cpu_s = time.process_time() - c0
    figures: dict[str, object] = {
        "log": str(log_path),
        "scans": total,
        "malformed_lines": reader.malformed_lines,
        "travel_m": round(float(travelled_distance_m(reference)[-1]), 2),
        "seed": seed,
        "scans_per_s": round(total / elapsed_s, 1),
        "scans_per_cpu_s": round(total / cpu_s, 1) if cpu_s > 0 else None,
    }
    figures.update(_scores(estimate, reference, ""))
    figures.update(_scores(odom, reference, "odom_"))
    if isinstance(mapper, PoseGraphMapper):
        loops = mapper.closures()
        figures["keyframes"] = len(mapper.keyframes)
        figures["loops_found"] = loops.found
        figures["loops_accepted"] = loops.accepted
        figures["loops_rejected"] = loops.rejected
    figures["grid_cells"] = list(grid.shape)
    figures["grid_resolution_m"] = grid.resolution_m
    return figures


def run_mapper_bench_all(
    folder: str | Path, **options: object
) -> list[dict[str, object]]:
    """:func:`run_mapper_bench_log` on every ``*.log`` / ``*.log.gz`` of ``folder``, sorted
    by name; ``options`` are passed on. Returns one figures dict per log.

    Raises:
        offboard.carmen.CarmenFormatError: the folder holds no log, or one cannot be read.
    """
    logs = sorted(p for p in Path(folder).iterdir()
                  if p.is_file() and (p.name.endswith(".log") or p.name.endswith(".log.gz")))
    if not logs:
        raise CarmenFormatError("no *.log or *.log.gz file in the folder", path=str(folder),
                                line_no=0)
    return [run_mapper_bench_log(p, **options) for p in logs]  # type: ignore[arg-type]
