"""Simulated scans of the shipped room for the kept-map tests: ray-cast from chosen true
poses (the world's geometry, the URG-04LX's beams, seeded range noise), no processes."""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import numpy as np

from convoy_runtime.tools.sim.raycast import cast_rays
from convoy_runtime.tools.sim.world_map import load_map, shipped_maps
from protocols import scip
from protocols.geometry import compose, relative
from protocols.messages import LaserScan, Pose2D

MOUNT_X_M = 0.05
Pose = tuple[float, float, float]


def route_poses(points: Sequence[tuple[float, float]], step_m: float = 0.02) -> list[Pose]:
    """True poses every ``step_m`` along straight legs through ``points``, facing along."""
    out: list[Pose] = []
    for (ax, ay), (bx, by) in itertools.pairwise(points):
        yaw = math.atan2(by - ay, bx - ax)
        n = max(1, math.ceil(math.hypot(bx - ax, by - ay) / step_m))
        out += [(ax + (bx - ax) * k / n, ay + (by - ay) * k / n, yaw) for k in range(n)]
    return out


def room_scans(truth: Sequence[Pose], *, odom_origin: Pose | None = None,
               true_origin: Pose | None = None, noise_m: float = 0.01, seed: int = 0,
               map_name: str = "room",
               circles: Sequence[tuple[float, float, float]] = ()) -> list[LaserScan]:
    """One scan per true pose. The odometry is exact but may be in its own frame: it reads
    ``odom_origin`` where the robot truly stands at ``true_origin`` (default: the first
    pose); with no ``odom_origin`` it is the world frame. ``circles`` (x, y, radius) are
    bodies standing in the room besides the map's obstacles."""
    world = load_map(shipped_maps()[map_name])
    segments = [w.as_tuple() for w in world.walls]
    bodies = [c.as_tuple() for c in world.circles] + list(circles)
    sensor = scip.DEFAULT_PARAMETERS
    beams = [sensor.step_angle_rad(s) for s in range(sensor.first_step, sensor.last_step + 1)]
    rmax = sensor.max_range_mm / 1000.0
    rng = np.random.default_rng(seed)
    origin = true_origin or truth[0]
    odom_at = odom_origin or origin
    scans = []
    for i, (x, y, yaw) in enumerate(truth):
        r = np.asarray(cast_rays(x + MOUNT_X_M * math.cos(yaw), y + MOUNT_X_M * math.sin(yaw),
                                 yaw, beams, segments, bodies, rmax))
        r = np.where(np.isfinite(r), r + rng.normal(0.0, noise_m, len(r)), 0.0)
        ox, oy, oyaw = compose(odom_at, relative(origin, (x, y, yaw)))
        scans.append(LaserScan(
            angle_min_rad=beams[0], angle_increment_rad=sensor.angle_increment_rad,
            range_min_m=sensor.min_range_mm / 1000.0, range_max_m=rmax,
            ranges_m=tuple(float(v) if v > 0 else 0.0 for v in r),
            odom_pose=Pose2D(x_m=ox, y_m=oy, yaw_rad=oyaw), stamp_ns=int(i * 1e8), seq=i,
            sender="r0"))
    return scans
