"""The mapping half of the offboard service, pure (no threads, no bus): registration, the
occupancy grid, loop closures, and kept maps (loading, localisation in them, saving).

:class:`MappingCore` is shared by the service (:mod:`offboard.service`) and
``convoy bench mapper --sim``; what it does is in its docstring and docs/mapping.md.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from offboard.grid import GridMap
from offboard.localize import Localisation, MapMatcher
from offboard.mapper import Mapper, MapperConfig, MapperError, MapperResult
from offboard.pose_graph import CorrectionLimiter, PoseGraphMapper
from offboard.saved_map import KeyframeScan, SavedMap
from protocols.geometry import compose, relative
from protocols.messages import LaserScan

__all__ = ["LocalisationError", "MapMode", "MappingCore", "scan_points_xy"]

log = logging.getLogger("convoy.offboard")

FloatPose = tuple[float, float, float]


def scan_points_xy(scan: LaserScan, mount_x_m: float) -> NDArray[np.float64]:
    """The scan's returns as ``(N, 2)`` points in the axle's frame (the scanner ``mount_x_m``
    ahead of it); no-return beams and ranges outside [range_min, range_max) left out."""
    ranges = np.asarray(scan.ranges_m, dtype=np.float64)
    angles = scan.angle_min_rad + scan.angle_increment_rad * np.arange(len(ranges))
    hit = (ranges >= max(scan.range_min_m, 1e-3)) & (ranges < scan.range_max_m)
    return np.column_stack([ranges[hit] * np.cos(angles[hit]) + mount_x_m,
                            ranges[hit] * np.sin(angles[hit])])


class LocalisationError(MapperError):
    """The robot is not (yet) localised in the kept map: the scan was not mapped."""


MapMode = Literal["map", "localize"]


class MappingCore:
    """Registration plus occupancy grid for one scanner: the mapping half of the service,
    pure (no threads, no bus), shared by the service and ``convoy bench mapper --sim``.

    With ``loop_closure`` the registration feeds a keyframe pose graph
    (:class:`offboard.pose_graph.PoseGraphMapper`); after a loop closure the grid is rebuilt
    from the keyframes' scans on their optimised poses (at most every
    ``rebuild_period_s`` of scan time), and the published correction glides to the
    optimised one through a :class:`~offboard.pose_graph.CorrectionLimiter`.

    With a kept map (``saved``) nothing is mapped until the robot is localised in it: from
    ``start_pose`` (its map pose at the first scan) refined by registration, or, when that is
    None or does not match, by the global search of :class:`offboard.localize.MapMatcher`
    (retried every ``relocalise_period_s`` of scan time; until then :meth:`process` raises
    :class:`LocalisationError`). Then ``mode = "map"`` keeps mapping: the saved graph is
    loaded into the pose graph, the front end seeded with its points, new keyframes extend
    it and the grid takes the new scans; ``mode = "localize"`` registers every scan against
    the kept map's points, which never change, and the kept map stays as loaded: the grid
    (:attr:`grid`, planned on and published) starts as its grid and takes the live scans, so
    that what moves is seen, but a save writes the kept map unchanged.

    Args:
        resolution_m: grid cell edge.
        voxel_size_m: kiss-icp fine map voxel edge.
        sensor_mount_x_m: the scanner ahead of the wheel axle; the mapper registers the
            axle's pose (the frame of the scans' ``odom_pose``), the grid traces from the
            scanner.
        loop_closure: keep the pose graph and close loops.
        rebuild_period_s: the least scan time between two grid rebuilds.
        correction_max_speed_mps, correction_max_yaw_rate_radps: the correction limiter's
            rates.
        saved: a kept map to start in (:func:`offboard.saved_map.load_saved_map`).
        mode: ``"map"`` (extend the kept map; needs ``loop_closure``) or ``"localize"``.
        start_pose: the robot's map pose at its first scan, None: unknown.
        relocalise_period_s: the least scan time between two localisation attempts.
        track_check_period_s: in ``localize`` mode, how often (scan time) the registered
            scan is scored against the kept map; ``lost_after_checks`` checks in a row below
            the acceptance score and the leader is declared lost: nothing is mapped or
            planned until the global search finds it again.
    """

    def __init__(self, *, resolution_m: float = 0.05, voxel_size_m: float = 0.05,
                 sensor_mount_x_m: float = 0.05, loop_closure: bool = False,
                 rebuild_period_s: float = 2.0, correction_max_speed_mps: float = 0.1,
                 correction_max_yaw_rate_radps: float = 0.1, saved: SavedMap | None = None,
                 mode: MapMode = "map", start_pose: FloatPose | None = None,
                 relocalise_period_s: float = 2.0, track_check_period_s: float = 1.0,
                 lost_after_checks: int = 3) -> None:
        if mode not in ("map", "localize"):
            raise MapperError(f"mode must be 'map' or 'localize', got {mode!r}")
        if saved is not None and mode == "map" and not loop_closure:
            raise MapperError("extending a kept map (mode = 'map') needs the pose graph "
                              "([mapper] loop_closure = true); or localise only "
                              "(mode = 'localize')")
        self.mount_x_m = sensor_mount_x_m
        self._config = MapperConfig(voxel_size_m=voxel_size_m)
        self.mapper: Mapper | PoseGraphMapper = (
            PoseGraphMapper(self._config) if loop_closure else Mapper(self._config))
        self.resolution_m = resolution_m
        self.mode: MapMode = mode
        self.saved = saved
        self.rebuild_period_s = rebuild_period_s
        self.rebuilds = 0
        self._limiter = CorrectionLimiter(max_speed_mps=correction_max_speed_mps,
                                          max_yaw_rate_radps=correction_max_yaw_rate_radps)
        self._keyframe_scans: list[tuple[NDArray[np.float64], NDArray[np.float64], float,
                                         float, FloatPose]] = []
        self._loops_seen = 0
        self._last_rebuild_s = -math.inf
        self.start_pose = start_pose
        self.relocalise_period_s = relocalise_period_s
        self.localisation: Localisation | None = None
        """How the robot was localised in the kept map (None: not yet, or no kept map)."""
        self.localisation_attempts = 0
        self.track_check_period_s = track_check_period_s
        self.lost_after_checks = lost_after_checks
        self.track_score: float | None = None
        """The last tracking check's score (``localize`` mode)."""
        self.times_lost = 0
        self._low_checks = 0
        self._next_check_s = -math.inf
        self._matcher: MapMatcher | None = None
        self._first_odom: FloatPose | None = None
        self._next_attempt_s = -math.inf
        if saved is not None:
            self._matcher = MapMatcher(saved.map_points_xy(), saved.poses, self._config)
            self.grid = GridMap.from_export(saved.grid, growth_margin_m=5.0,
                                            max_free_range_m=self.mapper.config.max_range_m)
        else:
            self.grid = self._new_grid()

    @property
    def localised(self) -> bool:
        """True once scans are mapped: always without a kept map."""
        return self.saved is None or self.localisation is not None

    def _new_grid(self) -> GridMap:
        return GridMap(resolution_m=self.resolution_m, initial_size_m=10.0,
                       max_free_range_m=self.mapper.config.max_range_m)

    def _localise(self, pts: NDArray[np.float64], odom: FloatPose, stamp_s: float) -> None:
        """Find the robot in the kept map and start the mapper there, or raise."""
        saved, matcher = self.saved, self._matcher
        assert saved is not None and matcher is not None
        if self._first_odom is None:
            self._first_odom = odom
        if stamp_s < self._next_attempt_s:
            raise LocalisationError("not localised in the kept map yet (next attempt in "
                                    f"{self._next_attempt_s - stamp_s:.1f} s)")
        self._next_attempt_s = stamp_s + self.relocalise_period_s
        self.localisation_attempts += 1
        loc: Localisation | None = None
        if self.start_pose is not None:
            # The configured pose was the first scan's; the robot may have moved since.
            guess = compose(self.start_pose, relative(self._first_odom, odom))
            loc = matcher.refine(pts, guess)
            if not loc.ok:
                log.warning("the start pose (%.2f, %.2f, %.2f) does not match the kept map "
                            "(%s): searching the whole map", *self.start_pose, loc.reason)
        if loc is None or not loc.ok:
            loc = matcher.relocalise(pts)
        if not loc.ok:
            raise LocalisationError(f"not localised in the kept map: {loc.reason}")
        self.localisation = loc
        log.info("localised in the kept map at (%.3f, %.3f, %.3f), %.0f %% of the scan on "
                 "the map (runner-up %.0f %%, %d hypotheses)", *loc.pose_xyyaw,
                 100 * loc.score, 100 * loc.runner_up, loc.hypotheses)
        if self.mode == "localize":
            self.mapper = Mapper(self._config)
            self.mapper.seed(saved.map_points_xy(), loc.pose_xyyaw, frozen=True)
            return
        mapper = self.mapper
        assert isinstance(mapper, PoseGraphMapper)
        mapper.load(saved.poses, saved.travel_m, saved.points_xy, saved.edges,
                    loc.pose_xyyaw)
        self._keyframe_scans = [
            (k.ranges_m.astype(np.float64), k.angles_rad(), k.range_min_m, k.range_max_m,
             (k.mount_x_m, 0.0, 0.0)) for k in saved.scans]

    def _check_tracking(self, pts: NDArray[np.float64], result: MapperResult,
                        stamp_s: float) -> None:
        """Score the registered scan against the kept map now and then; declare the leader
        lost (and raise) when it keeps failing."""
        matcher = self._matcher
        if matcher is None or stamp_s < self._next_check_s:
            return
        self._next_check_s = stamp_s + self.track_check_period_s
        self.track_score = matcher.score(pts, result.pose_xyyaw)
        if self.track_score >= matcher.rules.min_score:
            self._low_checks = 0
            return
        self._low_checks += 1
        if self._low_checks < self.lost_after_checks:
            return
        self.times_lost += 1
        self._low_checks = 0
        self.localisation = None
        self.start_pose = None  # where it started says nothing now: search the whole map
        self._first_odom = None
        self._next_attempt_s = -math.inf
        self.mapper = Mapper(self._config)
        raise LocalisationError(
            f"lost in the kept map: the scan at ({result.pose_xyyaw[0]:.2f}, "
            f"{result.pose_xyyaw[1]:.2f}) matched {100 * self.track_score:.0f} % of its points, "
            f"below {100 * matcher.rules.min_score:.0f} %, {self.lost_after_checks} checks in "
            "a row; searching the whole map")

    def process(self, scan: LaserScan) -> MapperResult:
        """Register ``scan`` seeded with its ``odom_pose`` and trace it into the grid.

        Raises:
            LocalisationError: a kept map is loaded and the robot is not localised in it.
            MapperError, GridError: the scan or its pose cannot be used.
        """
        mount = self.mount_x_m
        ranges = np.asarray(scan.ranges_m, dtype=np.float64)
        angles = scan.angle_min_rad + scan.angle_increment_rad * np.arange(len(ranges))
        pts = scan_points_xy(scan, mount)
        odom = (scan.odom_pose.x_m, scan.odom_pose.y_m, scan.odom_pose.yaw_rad)
        stamp_s = scan.stamp_ns * 1e-9
        if not self.localised:
            self._localise(pts, odom, stamp_s)
        mapper = self.mapper
        keyframes_before = len(mapper.keyframes) if isinstance(mapper, PoseGraphMapper) else 0
        result = mapper.process(pts, odom, stamp_s)
        if self.saved is not None and self.mode == "localize":
            self._check_tracking(pts, result, stamp_s)
        # In localize mode too: the grid the planner uses takes the live scans (what moves,
        # such as the robots behind the leader, is avoided and clears again); the kept map
        # itself (self.saved, what a save writes) is not changed.
        sensor = compose(result.pose_xyyaw, (mount, 0.0, 0.0))
        self.grid.integrate_ranges(sensor, ranges, angles, max_range_m=scan.range_max_m,
                                   min_range_m=scan.range_min_m, no_return=ranges <= 0.0)
        if not isinstance(mapper, PoseGraphMapper):
            return result
        if len(mapper.keyframes) > keyframes_before:
            self._keyframe_scans.append((ranges, np.asarray(angles, dtype=np.float64),
                                         scan.range_min_m, scan.range_max_m, (mount, 0.0, 0.0)))
        accepted = mapper.closures().accepted
        if accepted > self._loops_seen and stamp_s - self._last_rebuild_s >= self.rebuild_period_s:
            self._loops_seen = accepted
            self._last_rebuild_s = stamp_s
            t0 = time.perf_counter()
            self.rebuild_grid()
            log.info("loop closures: %d accepted; grid rebuilt from %d keyframes in %.0f ms",
                     accepted, len(self._keyframe_scans), 1e3 * (time.perf_counter() - t0))
        return dataclasses.replace(
            result, map_to_odom_xyyaw=self._limiter.step(result.map_to_odom_xyyaw, stamp_s))

    def rebuild_grid(self) -> None:
        """Rebuild the grid from every keyframe's scan on its optimised pose."""
        mapper = self.mapper
        if not isinstance(mapper, PoseGraphMapper):
            return
        poses = mapper.keyframe_poses()
        grid = self._new_grid()
        for pose, (ranges, angles, rmin, rmax, mount) in zip(
                poses, self._keyframe_scans, strict=False):
            sensor = compose((float(pose[0]), float(pose[1]), float(pose[2])), mount)
            grid.integrate_ranges(sensor, ranges, angles, max_range_m=rmax, min_range_m=rmin,
                                  no_return=ranges <= 0.0)
        self.grid = grid
        self.rebuilds += 1

    def saved_map(self, **info: Any) -> SavedMap:
        """What :func:`offboard.saved_map.save_map` writes: the graph, keyframes and grid.

        In ``mode = "localize"`` that is the kept map as loaded (it is not changed).

        Raises:
            MapperError: no pose graph (``loop_closure`` off), nothing mapped yet, or not
                localised in the kept map yet.
        """
        if not self.localised:
            raise MapperError("not localised in the kept map yet: nothing to save")
        if self.saved is not None and self.mode == "localize":
            return dataclasses.replace(self.saved, info={**self.saved.info, **info})
        mapper = self.mapper
        if not isinstance(mapper, PoseGraphMapper):
            raise MapperError("saving a map needs the pose graph ([mapper] loop_closure = "
                              "true): without it there are no keyframes to keep")
        if not mapper.keyframes:
            raise MapperError("nothing mapped yet: no keyframes to save")
        scans = [KeyframeScan(np.asarray(r, dtype=np.float32), float(a[0]) if len(a) else 0.0,
                              float(a[1] - a[0]) if len(a) > 1 else 0.0, rmin, rmax, m[0])
                 for r, a, rmin, rmax, m in self._keyframe_scans]
        poses = mapper.keyframe_poses()
        return SavedMap(
            poses=poses, travel_m=np.asarray([k.travel_m for k in mapper.keyframes]),
            points_xy=[k.points_xy for k in mapper.keyframes], edges=list(mapper.edges),
            scans=scans, grid=self.grid.export(),
            info={"mapper": {"voxel_size_m": self._config.voxel_size_m,
                             "max_range_m": self._config.max_range_m,
                             "resolution_m": self.resolution_m}, **info})
