"""``convoy bench relocalise``: global relocalisation in kept maps of the shipped worlds.

For each shipped map a kept map is built the way the offboard service builds one
(:class:`offboard.service.MappingCore` with the pose graph) from scans ray-cast along a route
through it (the world's geometry, the URG-04LX's beams, seeded 1 cm range noise, exact
odometry: the map is as good as the mapper makes it). Then, at ``samples`` random poses (a
random point of the route moved up to ``offset_m`` in a random direction, a random heading,
at least 0.25 m from every wall and obstacle), one scan is relocalised by the global search
(:meth:`offboard.localize.MapMatcher.relocalise`), and once more by registration from a
start pose off by ``start_error_m`` and ``start_error_rad``. Each attempt is *correct*
(accepted within 0.1 m and 0.05 rad of the truth), *wrong* (accepted elsewhere: the failure
that matters) or *refused* (no pose good enough, or ambiguous).

The scan helpers (:func:`route_poses`, :func:`room_scans`) are also the kept-map tests'.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Sequence

import numpy as np

from convoy_runtime.tools.sim.raycast import cast_rays
from convoy_runtime.tools.sim.world_map import WorldMap, load_map, shipped_maps
from protocols import scip
from protocols.geometry import compose, relative, wrap_angle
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


ROUTES: dict[str, list[tuple[float, float]]] = {
    "room": [(2.4, 0.6), (5.0, 1.0), (5.0, 3.8), (1.0, 4.0), (1.0, 2.0), (3.0, 1.5)],
    "lab": [(1.0, 1.0), (7.0, 1.0), (7.0, 5.0), (1.0, 5.0), (1.0, 1.5)],
}
"""The route each kept map is built from: the explore demo's way through the room's goals;
a lap of the lab hall."""


def _clearance_m(world: WorldMap, xy: np.ndarray) -> float:
    best = math.inf
    for x0, y0, x1, y1 in (w.as_tuple() for w in world.walls):
        d = np.array([x1 - x0, y1 - y0])
        t = float(np.clip(np.dot(xy - (x0, y0), d) / max(float(np.dot(d, d)), 1e-12), 0, 1))
        best = min(best, float(np.hypot(*(xy - (x0 + t * d[0], y0 + t * d[1])))))
    for cx, cy, r in (c.as_tuple() for c in world.circles):
        best = min(best, float(np.hypot(xy[0] - cx, xy[1] - cy)) - r)
    return best


def _inside(world: WorldMap, xy: np.ndarray) -> bool:
    """Inside the outer walls' bounds and not in a box (boxes are closed wall loops)."""
    bounds = world.bounds_m()
    if bounds is None:
        return False
    x_lo, y_lo, x_hi, y_hi = bounds
    if not (x_lo < xy[0] < x_hi and y_lo < xy[1] < y_hi):
        return False
    # A point in a box sees walls all around within the box's size: ray-cast 8 directions.
    ranges = cast_rays(float(xy[0]), float(xy[1]), 0.0,
                       [k * math.pi / 4 for k in range(8)],
                       [w.as_tuple() for w in world.walls], [], 20.0)
    return max(ranges) > 1.5


def run_relocalise_bench(*, maps: Sequence[str] = ("room", "lab"), samples: int = 40,
                         seed: int = 0, offset_m: float = 0.5, start_error_m: float = 0.2,
                         start_error_rad: float = 0.1) -> list[dict[str, object]]:
    """One row per map (see the module docstring): counts and mean times of both searches."""
    from offboard.localize import MapMatcher
    from offboard.mapper import MapperConfig
    from offboard.mapping_core import MappingCore, scan_points_xy

    rows: list[dict[str, object]] = []
    rng = np.random.default_rng(seed)
    for name in maps:
        world = load_map(shipped_maps()[name])
        core = MappingCore(loop_closure=True)
        route = route_poses(ROUTES[name], step_m=0.06)
        for scan in room_scans(route, seed=seed, map_name=name):
            core.process(scan)
        saved = core.saved_map()
        matcher = MapMatcher(saved.map_points_xy(), saved.poses, MapperConfig())
        truths: list[Pose] = []
        while len(truths) < samples:
            base = route[int(rng.integers(len(route)))]
            ang, dist = rng.uniform(-math.pi, math.pi), offset_m * math.sqrt(rng.uniform())
            xy = np.array([base[0] + dist * math.cos(ang), base[1] + dist * math.sin(ang)])
            if _inside(world, xy) and _clearance_m(world, xy) >= 0.25:
                truths.append((float(xy[0]), float(xy[1]), float(rng.uniform(-math.pi,
                                                                             math.pi))))
        scans = room_scans(truths, seed=seed + 1, map_name=name)
        counts = {"correct": 0, "wrong": 0, "refused": 0, "ambiguous": 0}
        start_counts = {"correct": 0, "wrong": 0, "refused": 0}
        search_s = refine_s = 0.0
        for truth, scan in zip(truths, scans, strict=True):
            pts = scan_points_xy(scan, MOUNT_X_M)
            t0 = time.perf_counter()
            loc = matcher.relocalise(pts)
            search_s += time.perf_counter() - t0
            verdict = _verdict(loc.ok, loc.pose_xyyaw, truth)
            counts[verdict] += 1
            if not loc.ok and loc.reason.startswith("ambiguous"):
                counts["ambiguous"] += 1
            side = rng.uniform(-math.pi, math.pi)
            guess = (truth[0] + start_error_m * math.cos(side),
                     truth[1] + start_error_m * math.sin(side),
                     truth[2] + start_error_rad * (1 if rng.uniform() < 0.5 else -1))
            t0 = time.perf_counter()
            ref = matcher.refine(pts, guess)
            refine_s += time.perf_counter() - t0
            start_counts[_verdict(ref.ok, ref.pose_xyyaw, truth)] += 1
        rows.append({
            "map": name, "keyframes": saved.keyframe_count, "samples": samples,
            "hypotheses": len(matcher.candidates()),
            "search_correct": counts["correct"], "search_wrong": counts["wrong"],
            "search_refused": counts["refused"], "search_ambiguous": counts["ambiguous"],
            "search_ms": round(1e3 * search_s / samples, 1),
            "start_correct": start_counts["correct"], "start_wrong": start_counts["wrong"],
            "start_refused": start_counts["refused"],
            "start_ms": round(1e3 * refine_s / samples, 1),
        })
    return rows


def _verdict(ok: bool, pose: Pose, truth: Pose) -> str:
    if not ok:
        return "refused"
    close = (math.hypot(pose[0] - truth[0], pose[1] - truth[1]) <= 0.1
             and abs(wrap_angle(pose[2] - truth[2])) <= 0.05)
    return "correct" if close else "wrong"


def print_relocalise_bench(rows: list[dict[str, object]]) -> None:
    """The bench's table on stdout."""
    print("map   kf  samples  hyps | search: correct wrong refused (ambiguous)   ms | "
          "from start: correct wrong refused   ms")
    for r in rows:
        print(f"{r['map']:<5} {r['keyframes']:>3} {r['samples']:>8} {r['hypotheses']:>5} | "
              f"{r['search_correct']:>15} {r['search_wrong']:>5} {r['search_refused']:>7} "
              f"({r['search_ambiguous']:>9}) {r['search_ms']:>6} | "
              f"{r['start_correct']:>19} {r['start_wrong']:>5} {r['start_refused']:>7} "
              f"{r['start_ms']:>5}")
