"""``convoy bench mapper --sim``: the mapper in the simulated unknown room, against ground truth.

Lockstep and in-process, so a seed names one run: the world's physics core
(:class:`~convoy_runtime.tools.sim.world.World`, with wheel slip and unequal wheel radii, so wheel
odometry drifts), the virtual URG-04LX (:class:`~convoy_runtime.tools.sim.virtual_urg.VirtualUrg`,
its SCIP 2.0 bytes decoded by :mod:`protocols.scip`, range noise included) ray-casting the room
from the leader's true pose, odometry integrated from the encoder counts as the robot's
Arduino driver does, and every scan sent through the wire codec as a :class:`LaserScan` with
its odometry pose into :class:`offboard.service.MappingCore`, exactly as the service maps. The
leader is driven by pure pursuit (:class:`convoy_runtime.engine.control.pursuit.PathTracker`) on its true pose through
the room's goals A, B, C, D.

Reported: the absolute trajectory error (RMS, after and without SE(2) alignment) of the
mapper and of odometry alone against ground truth, the final drift of both, and
``map_distance_errors``: for each named ``[[measure]]`` segment of the map, the wall-to-wall
distance measured on the occupancy grid against the true one, in %.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Sequence

import numpy as np

from convoy_runtime.engine.control.pursuit import PathTracker
from convoy_runtime.tools.sim.raycast import cast_rays
from convoy_runtime.tools.sim.virtual_urg import VirtualUrg
from convoy_runtime.tools.sim.world import RobotParams, World
from convoy_runtime.tools.sim.world_map import WorldMap, load_map, shipped_maps
from offboard.metrics import absolute_trajectory_error_m, final_drift_m
from offboard.service import MappingCore
from protocols import scip
from protocols.codec import decode, encode
from protocols.geometry import wrap_angle
from protocols.messages import LaserScan, Pose2D

__all__ = ["ROOM_ROUTE", "run_mapper_bench_sim"]

ROOM_ROUTE: tuple[tuple[float, float], ...] = (
    (2.4, 0.6), (5.0, 1.0), (5.0, 3.8), (1.0, 4.0), (1.0, 2.0), (3.0, 1.5),
)
"""The leader's start and route in the shipped room: goals A, B, C, then around the table
(a waypoint at (1.0, 2.0)), then D."""

_DT_S = 0.01
_SCAN_PERIOD_S = 0.1


def _densify(points: Sequence[tuple[float, float]], step_m: float = 0.05
             ) -> list[tuple[float, float]]:
    out = [points[0]]
    for (ax, ay), (bx, by) in itertools.pairwise(points):
        n = max(1, math.ceil(math.hypot(bx - ax, by - ay) / step_m))
        out.extend((ax + (bx - ax) * k / n, ay + (by - ay) * k / n) for k in range(1, n + 1))
    return out


def _decode_scans(raw: bytes) -> list[scip.ScanReply]:
    scans: list[scip.ScanReply] = []
    start = 0
    while True:
        end = scip.find_reply_end(raw, start)
        if end < 0:
            return scans
        scans.append(scip.decode_scan(scip.parse_reply(raw[start:end])))
        start = end


def run_mapper_bench_sim(
    *,
    seed: int = 0,
    map_name: str = "room",
    route: Sequence[tuple[float, float]] = ROOM_ROUTE,
    cruise_mps: float = 0.2,
    noise_sigma_m: float = 0.01,
    slip_sigma: float = 0.02,
    radius_error_left: float = 0.01,
    radius_error_right: float = -0.01,
    mount_x_m: float = 0.05,
    resolution_m: float = 0.05,
    max_sim_s: float = 240.0,
) -> dict[str, object]:
    """Drive the leader along ``route`` in ``map_name`` and score the mapper.

    Args:
        seed: seeds the wheel slip and the scanner's range noise.
        map_name: a shipped map (or a path) with ``[[measure]]`` segments.
        route: start position, then the points to pass (m, map frame); the robot starts
            facing the first one.
        cruise_mps: the leader's speed along the route.
        noise_sigma_m: the scanner's range noise (std. dev., m).
        slip_sigma, radius_error_left, radius_error_right: the odometry errors
            (fractions; see :class:`~convoy_runtime.tools.sim.world_config.DynamicsSettings`).
        mount_x_m: the scanner ahead of the axle.
        resolution_m: grid cell edge.
        max_sim_s: give up driving after this much simulated time.

    Returns a JSON-ready dict: ``scans``, ``sim_s``, ``travel_m``, ``scans_per_s``,
    ``ate_m`` / ``ate_unaligned_m`` / ``drift_m`` of the mapper, the same prefixed ``odom_``,
    ``map_distance_errors`` (name → {true_m, measured_m, error_m, error_pct}) and
    ``max_map_error_pct``.
    """
    world_map: WorldMap = load_map(shipped_maps().get(map_name, map_name))
    world = World(world_map, seed=seed)
    params = RobotParams(slip_sigma=slip_sigma, radius_error_left=radius_error_left,
                         radius_error_right=radius_error_right)
    x0, y0 = route[0]
    yaw0 = math.atan2(route[1][1] - y0, route[1][0] - x0)
    world.add_robot("r0", x_m=x0, y_m=y0, yaw_rad=yaw0, params=params)
    sensor = scip.DEFAULT_PARAMETERS
    beams = [sensor.step_angle_rad(s) for s in range(sensor.first_step, sensor.last_step + 1)]
    segments = [w.as_tuple() for w in world_map.walls]
    circles = [c.as_tuple() for c in world_map.circles]

    def ranges(_at_s: float) -> list[float]:
        x, y, yaw = world.pose_tuple("r0")
        return cast_rays(x + mount_x_m * math.cos(yaw), y + mount_x_m * math.sin(yaw), yaw,
                         beams, segments, circles, sensor.max_range_mm / 1000.0)

    urg = VirtualUrg(range_fn=ranges, noise_sigma_m=noise_sigma_m, seed=seed, now_s=0.0)
    urg.receive(scip.build_md(start_step=sensor.first_step, end_step=sensor.last_step), 0.0)
    tracker = PathTracker(lookahead_m=0.35, cruise_mps=cruise_mps, max_omega_radps=1.5,
                          decel_mps2=0.5)
    tracker.set_path(_densify(route))
    core = MappingCore(resolution_m=resolution_m, sensor_mount_x_m=mount_x_m, loop_closure=True)

    m_per_tick = 2.0 * math.pi * params.wheel_radius_m / params.ticks_per_rev
    odom = [x0, y0, yaw0]
    counts = world.encoder_counts("r0")
    truth: list[tuple[float, float, float]] = []
    est: list[tuple[float, float, float]] = []
    odo_track: list[tuple[float, float, float]] = []
    mapper_s = 0.0
    seq = 0
    t = 0.0
    next_scan_s = _SCAN_PERIOD_S
    end = route[-1]
    while t < max_sim_s:
        x, y, yaw = world.pose_tuple("r0")
        if math.hypot(end[0] - x, end[1] - y) < 0.06:
            break
        v, w = tracker.command(x, y, yaw)
        half = 0.5 * w * params.wheel_base_m
        world.set_wheel_setpoints("r0", (v - half) / params.wheel_radius_m,
                                  (v + half) / params.wheel_radius_m)
        world.step(_DT_S)
        t += _DT_S
        new_counts = world.encoder_counts("r0")
        d_l = (new_counts[0] - counts[0]) * m_per_tick
        d_r = (new_counts[1] - counts[1]) * m_per_tick
        counts = new_counts
        ds, dyaw = 0.5 * (d_l + d_r), (d_r - d_l) / params.wheel_base_m
        mid = odom[2] + 0.5 * dyaw
        odom = [odom[0] + ds * math.cos(mid), odom[1] + ds * math.sin(mid),
                wrap_angle(odom[2] + dyaw)]
        if t + 1e-9 < next_scan_s:
            continue
        next_scan_s += _SCAN_PERIOD_S
        for reply in _decode_scans(urg.poll(t)):
            seq += 1
            scan = LaserScan(
                angle_min_rad=sensor.step_angle_rad(reply.start_step),
                angle_increment_rad=sensor.angle_increment_rad,
                range_min_m=sensor.min_range_mm / 1000.0,
                range_max_m=sensor.max_range_mm / 1000.0,
                ranges_m=tuple(0.0 if scip.is_error_reading(r) else r / 1000.0
                               for r in reply.ranges_mm),
                odom_pose=Pose2D(x_m=odom[0], y_m=odom[1], yaw_rad=odom[2]),
                stamp_ns=int(t * 1e9), seq=seq, sender="r0",
            )
            wire = decode(encode(scan), LaserScan)
            t0 = time.perf_counter()
            result = core.process(wire)
            mapper_s += time.perf_counter() - t0
            est.append(result.pose_xyyaw)
            truth.append(world.pose_tuple("r0"))
            odo_track.append((odom[0], odom[1], odom[2]))
    ref = np.asarray(truth)
    errors: dict[str, dict[str, float | None]] = {}
    worst = 0.0
    for m in world_map.measures:
        measured = core.grid.measure_distance_m((m.x1_m, m.y1_m), (m.x2_m, m.y2_m))
        if measured is None:
            errors[m.name] = {"true_m": m.true_length_m, "measured_m": None, "error_m": None,
                              "error_pct": None}
            worst = math.inf
            continue
        err = measured - m.true_length_m
        pct = 100.0 * abs(err) / m.true_length_m
        worst = max(worst, pct)
        errors[m.name] = {"true_m": m.true_length_m, "measured_m": round(measured, 4),
                          "error_m": round(err, 4), "error_pct": round(pct, 3)}
    travel = float(np.sum(np.hypot(*np.diff(ref[:, :2], axis=0).T))) if len(ref) > 1 else 0.0
    figures: dict[str, object] = {
        "map": world_map.name, "seed": seed, "scans": len(est), "sim_s": round(t, 2),
        "travel_m": round(travel, 2),
        "route_completed": bool(math.hypot(end[0] - ref[-1, 0], end[1] - ref[-1, 1]) < 0.1)
        if len(ref) else False,
        "scans_per_s": round(len(est) / mapper_s, 1) if mapper_s > 0 else None,
    }
    for prefix, track in (("", np.asarray(est)), ("odom_", np.asarray(odo_track))):
        figures[f"{prefix}ate_m"] = round(absolute_trajectory_error_m(track, ref), 4)
        figures[f"{prefix}ate_unaligned_m"] = round(
            absolute_trajectory_error_m(track, ref, align=False), 4)
        figures[f"{prefix}drift_m"] = round(final_drift_m(track, ref), 4)
    figures["map_distance_errors"] = errors
    figures["max_map_error_pct"] = round(worst, 3) if math.isfinite(worst) else None
    figures["grid_cells"] = list(core.grid.shape)
    return figures
