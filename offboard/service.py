"""The offboard service (``convoy offboard``): maps the leader's scans and plans its path.

The shell around the pure cores :class:`offboard.mapper.Mapper`,
:class:`offboard.grid.GridMap` and :class:`offboard.planner.Planner`:

- **Mapper thread.** The leader's :class:`LaserScan` stream arrives through a
  :class:`~convoy_runtime.engine.bus.RingChannel` (bounded: the oldest scans are dropped when the
  mapper falls behind) and is read on this thread, never in the transport's callback; when
  scans are queued it skips to the newest. Each scan is registered seeded with the scan's
  ``odom_pose``, ray-traced into the grid, and answered with a :class:`MapCorrection` on the
  leader's ``correction`` key (scan rate). The grid goes out on ``map`` at ``map_rate_hz``;
  a queryable on the same key hands the latest grid to late joiners.
- **Planner thread.** Goals arrive as a :class:`GoalList` on ``goals`` (a new list replaces
  the old; unfinished goals are reported cancelled). Every ``1 / replan_rate_hz`` it plans
  from the leader's pose (its ``pose`` key) to the active goal on the inflated grid, unknown
  cells free, and publishes the :class:`Path` on ``plan``; when a fresh grid shows the path
  ahead blocked it replans at once. It reports each goal on ``goal_status``: ``active``,
  ``reached`` (leader within the goal's tolerance), or ``unreachable`` with the planner's
  reason once no path was found for ``unreachable_after_s``. With no goal left it publishes
  an empty path, so the leader stands still but stays supervised.

A liveliness token on ``offboard/alive`` tells the leader the service is up. Everything is
stopped and joined by :meth:`OffboardService.close`; :func:`run_offboard` is the process.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path as PathType
from typing import Any, Literal
from urllib.parse import quote, unquote

import numpy as np
from numpy.typing import NDArray

from convoy_runtime.engine.bus import Bus, LatestChannel, Received, RingChannel, Subscription
from offboard.grid import GridError, GridExport, GridMap
from offboard.localize import Localisation, MapMatcher
from offboard.mapper import Mapper, MapperConfig, MapperError, MapperResult
from offboard.planner import Planner, PlannerConfig, is_path_blocked
from offboard.pose_graph import CorrectionLimiter, PoseGraphMapper
from offboard.saved_map import KeyframeScan, SavedMap, SavedMapError, load_saved_map, save_map
from offboard.settings import OffboardSettings
from protocols.geometry import compose, relative
from protocols.keys import fleet_key, robot_key
from protocols.messages import (
    Goal,
    GoalList,
    GoalState,
    GoalStatus,
    LaserScan,
    MapCorrection,
    OccupancyGrid,
    Path,
    Pose2D,
    PoseEstimate,
)

__all__ = [
    "LocalisationError",
    "MappingCore",
    "OffboardService",
    "OffboardStats",
    "grid_message",
    "request_map_save",
    "run_offboard",
    "scan_points_xy",
]

log = logging.getLogger("convoy.offboard")

_MAX_GRID_CELLS_SIDE = 8192
FloatPose = tuple[float, float, float]
_TRAJECTORY_CAPACITY = 200_000


_SAVE_TIMEOUT_S = 20.0
"""How long a map_save query waits for the mapper thread to write the folder."""


@dataclass
class _SaveRequest:
    path: PathType
    overwrite: bool
    done: threading.Event = field(default_factory=threading.Event)
    error: str = ""


@dataclass
class OffboardStats:
    """Counters of one service run (a snapshot is returned by :attr:`OffboardService.stats`)."""

    scans_processed: int = 0
    scans_skipped: int = 0
    """Scans the mapper never saw: dropped by the ring when full, or skipped when behind."""
    scans_rejected: int = 0
    """Scans the mapper or the grid refused (bad shapes, non-finite poses)."""
    scans_unlocalised: int = 0
    """Scans that came while the leader was not localised in the kept map (not mapped)."""
    localisation: dict[str, Any] = field(default_factory=dict)
    """With a kept map: how the leader was localised in it (pose, score, runner_up,
    hypotheses, attempts); empty until it is."""
    maps_saved: int = 0
    corrections_published: int = 0
    grids_published: int = 0
    plans_published: int = 0
    replans_blocked: int = 0
    """Replans triggered at once by an obstacle on the path ahead."""
    plan_failures: int = 0
    mapper_time_s: float = 0.0
    plan_time_max_s: float = 0.0
    goal_events: list[tuple[str, str, str]] = field(default_factory=list)
    """(goal name, state, reason) in the order they were reported."""


def grid_message(export: GridExport, *, sender: str = "offboard", seq: int = 0) -> OccupancyGrid:
    """The wire :class:`OccupancyGrid` of a grid export (row 0 at the lowest y)."""
    rows, cols = export.shape
    return OccupancyGrid(
        resolution_m=export.resolution_m, width=cols, height=rows,
        origin_x_m=export.origin_xy_m[0], origin_y_m=export.origin_xy_m[1],
        cells=np.ascontiguousarray(export.data, dtype=np.int8).tobytes(), sender=sender,
        seq=seq,
    )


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
    """

    def __init__(self, *, resolution_m: float = 0.05, voxel_size_m: float = 0.05,
                 sensor_mount_x_m: float = 0.05, loop_closure: bool = False,
                 rebuild_period_s: float = 2.0, correction_max_speed_mps: float = 0.1,
                 correction_max_yaw_rate_radps: float = 0.1, saved: SavedMap | None = None,
                 mode: MapMode = "map", start_pose: FloatPose | None = None,
                 relocalise_period_s: float = 2.0) -> None:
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


class OffboardService:
    """Mapper and planner for one leader, on ``bus``. :meth:`start`, then :meth:`close`.

    Args:
        settings: the service's configuration.
        bus: an open bus (not closed here).
        clock_s: monotonic clock (s) for rates and ages.
    """

    def __init__(self, settings: OffboardSettings, *, bus: Bus,
                 clock_s: Any = time.monotonic) -> None:
        self.settings = settings
        self._bus = bus
        self._clock_s = clock_s
        fleet, leader = settings.fleet, settings.leader
        self._scan_key = robot_key(fleet, leader, "scan")
        self._pose_key = robot_key(fleet, leader, "pose")
        self._correction_key = robot_key(fleet, leader, "correction")
        self._map_key = fleet_key(fleet, "map")
        self._plan_key = fleet_key(fleet, "plan")
        self._goals_key = fleet_key(fleet, "goals")
        self._status_key = fleet_key(fleet, "goal_status")
        self._save_key = fleet_key(fleet, "offboard/map_save")
        ms, ps = settings.mapper, settings.planner
        saved = load_saved_map(settings.map) if settings.map is not None else None
        self.core = MappingCore(resolution_m=ms.resolution_m, voxel_size_m=ms.voxel_size_m,
                                sensor_mount_x_m=ms.sensor_mount_x_m,
                                loop_closure=ms.loop_closure,
                                rebuild_period_s=ms.rebuild_period_s,
                                correction_max_speed_mps=ms.correction_max_speed_mps,
                                correction_max_yaw_rate_radps=ms.correction_max_yaw_rate_radps,
                                saved=saved, mode=settings.mode,
                                start_pose=settings.start_pose,
                                relocalise_period_s=settings.relocalise_period_s)
        if saved is not None:
            log.info("kept map %s: %d keyframes, %dx%d grid; mode %s, start %s",
                     settings.map, saved.keyframe_count, *saved.grid.shape, settings.mode,
                     settings.start_pose or "unknown (global search)")
        self._localised = threading.Event()
        if self.core.localised:
            self._localised.set()
        self._save_requests: collections.deque[_SaveRequest] = collections.deque()
        self._last_localisation_error = ""
        self._planner = Planner(PlannerConfig(robot_radius_m=ps.robot_radius_m,
                                              inflation_margin_m=ps.inflation_margin_m))
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._subs: list[Subscription] = []
        self._ring: RingChannel[LaserScan] | None = None
        self._poses: LatestChannel[PoseEstimate] | None = None
        self._stats = OffboardStats()
        self._snapshot: GridExport | None = None
        self._snapshot_version = 0
        self._grid_msg: OccupancyGrid | None = None
        self._goals: list[Goal] = []
        self._goal_index = 0
        self._goals_version = 0
        self._path_xy: np.ndarray = np.zeros((0, 2))
        self.trajectory: collections.deque[tuple[int, float, float, float]] = collections.deque(
            maxlen=_TRAJECTORY_CAPACITY)
        """(scan stamp ns, x_m, y_m, yaw_rad) of every registered scan, map frame."""

    # -- lifecycle --------------------------------------------------------------------------

    def start(self) -> None:
        """Subscribe, serve the map, declare presence and start both threads."""
        bus = self._bus
        self._ring = bus.subscribe_ring(self._scan_key, LaserScan, self.settings.mapper.ring_capacity)
        self._poses = bus.subscribe_latest(self._pose_key, PoseEstimate)
        self._subs.append(bus.subscribe(self._goals_key, GoalList, self._on_goals))
        self._subs.append(bus.serve(self._map_key, self._on_map_query))
        self._subs.append(bus.serve(self._save_key, self._on_save_query))
        if self.core.saved is not None:
            # The kept map is there before the first scan: published, and planned on.
            export = self.core.grid.export()
            with self._wake:
                self._snapshot = export
                self._snapshot_version += 1
            self._publish_grid(export)
        self._stop.clear()
        for name, target in (("offboard-mapper", self._mapper_loop),
                             ("offboard-planner", self._planner_loop)):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)
        # Presence last: whoever sees it finds the service answering.
        self._subs.append(bus.declare_token(fleet_key(self.settings.fleet, "offboard/alive")))
        log.info("offboard up: mapping %s, planning on %s", self._scan_key, self._plan_key)

    def close(self) -> None:
        """Stop and join the threads, undeclare everything (idempotent; the bus stays open)."""
        self._stop.set()
        with self._wake:
            self._wake.notify_all()
        for thread in self._threads:
            thread.join(timeout=5.0)
            if thread.is_alive():
                log.error("offboard thread %s did not stop within 5 s", thread.name)
        self._threads.clear()
        for sub in reversed(self._subs):
            sub.close()
        self._subs.clear()
        for channel in (self._ring, self._poses):
            if channel is not None:
                channel.close()
        self._ring = self._poses = None

    def __enter__(self) -> OffboardService:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- accessors --------------------------------------------------------------------------

    @property
    def stats(self) -> OffboardStats:
        """A snapshot of the counters."""
        with self._lock:
            snap = OffboardStats(**{k: v for k, v in self._stats.__dict__.items()
                                    if k not in ("goal_events", "localisation")})
            snap.goal_events = list(self._stats.goal_events)
            snap.localisation = dict(self._stats.localisation)
            if self._ring is not None:
                snap.scans_skipped += self._ring.dropped
            return snap

    def latest_grid(self) -> OccupancyGrid | None:
        """The last grid published (None before the first)."""
        with self._lock:
            return self._grid_msg

    def grid_export(self) -> GridExport | None:
        """The latest grid snapshot (what the planner uses), None before the first scan."""
        with self._lock:
            return self._snapshot

    def measure_distance_m(self, start_xy_m: tuple[float, float],
                           end_xy_m: tuple[float, float]) -> float | None:
        """A wall-to-wall distance on the current grid (see :meth:`GridMap.measure_distance_m`).

        Call it after :meth:`close` (the grid belongs to the mapper thread while it runs).
        """
        return self.core.grid.measure_distance_m(start_xy_m, end_xy_m)

    # -- callbacks (transport threads) ------------------------------------------------------

    def _on_goals(self, rec: Received[GoalList]) -> None:
        with self._wake:
            cancelled = self._goals[self._goal_index:]
            self._goals = list(rec.msg.goals)
            self._goal_index = 0
            self._goals_version += 1
            self._path_xy = np.zeros((0, 2))
            self._wake.notify_all()
        for goal in cancelled:
            self._report(goal.name, GoalState.CANCELLED, "replaced by a new goal list")
        log.info("goals: %s", " ".join(g.name for g in rec.msg.goals) or "(none)")

    def _on_map_query(self, key: str, params: dict[str, str]) -> list[tuple[str, OccupancyGrid]]:
        grid = self.latest_grid()
        return [] if grid is None else [(self._map_key, grid)]

    def _on_save_query(self, key: str, params: dict[str, str]) -> list[tuple[str, GoalStatus]]:
        """``offboard/map_save?path=P[;overwrite=1]``: the mapper thread writes the map."""
        path = unquote(params.get("path", ""))
        if not path or not PathType(path).is_absolute():
            return [(self._save_key, self._save_reply(False, f"the folder must be an absolute "
                                                             f"path, got {path!r}"))]
        request = _SaveRequest(PathType(path), params.get("overwrite", "") in ("1", "true"))
        with self._lock:
            self._save_requests.append(request)
        if not request.done.wait(_SAVE_TIMEOUT_S):
            return [(self._save_key, self._save_reply(False, "the mapper did not save within "
                                                             f"{_SAVE_TIMEOUT_S:g} s"))]
        return [(self._save_key, self._save_reply(request.error == "", request.error
                                                  or str(request.path)))]

    def _save_reply(self, ok: bool, reason: str) -> GoalStatus:
        return GoalStatus(goal_name="map_save",
                          state=GoalState.REACHED if ok else GoalState.UNREACHABLE,
                          reason=reason[:256], sender=self._bus.node_id)

    def save_map(self, folder: str | PathType, *, overwrite: bool = False) -> PathType:
        """Write the map as a kept-map folder (call from the mapper thread, or when stopped).

        Raises:
            MapperError, SavedMapError: nothing to save, or the folder cannot be written.
        """
        saved = self.core.saved_map(source=f"convoy offboard, fleet {self.settings.fleet}, "
                                           f"leader {self.settings.leader}")
        out = save_map(saved, folder, overwrite=overwrite)
        with self._lock:
            self._stats.maps_saved += 1
        log.info("map saved to %s (%d keyframes)", out, saved.keyframe_count)
        return out

    def _serve_save_requests(self) -> None:
        while True:
            with self._lock:
                if not self._save_requests:
                    return
                request = self._save_requests.popleft()
            try:
                request.path = self.save_map(request.path, overwrite=request.overwrite)
            except (MapperError, SavedMapError) as exc:
                request.error = str(exc)
                log.warning("map not saved: %s", exc)
            request.done.set()

    # -- mapper thread ----------------------------------------------------------------------

    def _mapper_loop(self) -> None:
        ring = self._ring
        assert ring is not None
        ms = self.settings.mapper
        next_snapshot_s = 0.0
        next_map_s = 0.0
        while not self._stop.is_set():
            self._serve_save_requests()
            rec = ring.recv(timeout_s=0.1)
            if rec is None:
                continue
            behind = ring.drain()
            if behind:
                # Behind: the newest scan is worth more than the queue (odometry bridges).
                with self._lock:
                    self._stats.scans_skipped += len(behind)
                rec = behind[-1]
            self._process(rec.msg)
            now_s = self._clock_s()
            if now_s >= next_snapshot_s:
                next_snapshot_s = now_s + ms.snapshot_period_s
                export = self.core.grid.export()
                with self._wake:
                    self._snapshot = export
                    self._snapshot_version += 1
                    self._wake.notify_all()
                if now_s >= next_map_s:
                    next_map_s = now_s + 1.0 / ms.map_rate_hz
                    self._publish_grid(export)

    def _process(self, scan: LaserScan) -> None:
        t0 = time.perf_counter()
        try:
            result = self.core.process(scan)
        except LocalisationError as exc:
            with self._lock:
                self._stats.scans_unlocalised += 1
            if "next attempt" not in str(exc) and str(exc) != self._last_localisation_error:
                log.error("%s; the planner waits (no plan, no correction)", exc)
            self._last_localisation_error = str(exc)
            return
        except (MapperError, GridError) as exc:
            with self._lock:
                self._stats.scans_rejected += 1
            log.warning("scan %d rejected by the mapper: %s", scan.seq, exc)
            return
        cx, cy, cyaw = result.map_to_odom_xyyaw
        self._bus.publish(self._correction_key, MapCorrection(
            map_from_odom=Pose2D(x_m=cx, y_m=cy, yaw_rad=cyaw), odom_stamp_ns=scan.stamp_ns,
            seq=scan.seq, sender=self._bus.node_id,
        ))
        x, y, yaw = result.pose_xyyaw
        self.trajectory.append((scan.stamp_ns, x, y, yaw))
        if not self._localised.is_set():
            loc = self.core.localisation
            with self._lock:
                self._stats.localisation = {} if loc is None else {
                    "pose": [round(v, 4) for v in loc.pose_xyyaw], "score": round(loc.score, 3),
                    "runner_up": round(loc.runner_up, 3), "hypotheses": loc.hypotheses,
                    "attempts": self.core.localisation_attempts}
            self._localised.set()
        with self._lock:
            self._stats.scans_processed += 1
            self._stats.corrections_published += 1
            self._stats.mapper_time_s += time.perf_counter() - t0

    def _publish_grid(self, export: GridExport) -> None:
        rows, cols = export.shape
        if max(rows, cols) > _MAX_GRID_CELLS_SIDE:
            log.warning("grid %dx%d is too large to publish", rows, cols)
            return
        with self._lock:
            seq = self._stats.grids_published
        msg = grid_message(export, sender=self._bus.node_id, seq=seq % 2**32)
        with self._lock:
            self._grid_msg = msg
            self._stats.grids_published += 1
        self._bus.publish(self._map_key, msg)

    # -- planner thread ---------------------------------------------------------------------

    def _leader_xy(self) -> tuple[float, float] | None:
        poses = self._poses
        rec = poses.get(self._pose_key) if poses is not None else None
        if rec is None:
            return None
        if (time.monotonic_ns() - rec.recv_mono_ns) * 1e-9 > self.settings.planner.pose_stale_s:
            return None
        return rec.msg.pose.x_m, rec.msg.pose.y_m

    def _planner_loop(self) -> None:
        ps = self.settings.planner
        period_s = 1.0 / ps.replan_rate_hz
        next_plan_s = 0.0
        seen_goals = -1
        seen_snapshot = 0
        failing_since_s: float | None = None
        while not self._stop.is_set():
            with self._wake:
                timeout_s = max(0.0, next_plan_s - self._clock_s())
                if (self._goals_version == seen_goals
                        and self._snapshot_version == seen_snapshot and timeout_s > 0):
                    self._wake.wait(timeout_s)
                if self._stop.is_set():
                    return
                goals_changed = self._goals_version != seen_goals
                new_map = self._snapshot_version != seen_snapshot
                seen_goals, seen_snapshot = self._goals_version, self._snapshot_version
                snapshot = self._snapshot
            now_s = self._clock_s()
            if goals_changed:
                failing_since_s = None
                self._announce_active()
            xy = self._leader_xy()
            goal = self._active_goal()
            if goal is not None and xy is not None and math.hypot(
                    goal.x_m - xy[0], goal.y_m - xy[1]) <= goal.tolerance_m:
                self._advance(goal, GoalState.REACHED, "")
                failing_since_s = None
                goal = self._active_goal()
                next_plan_s = 0.0
            blocked = (new_map and not goals_changed and snapshot is not None
                       and self._path_blocked(snapshot, xy))
            if blocked:
                with self._lock:
                    self._stats.replans_blocked += 1
            if not (goals_changed or blocked or now_s >= next_plan_s or next_plan_s == 0.0):
                continue
            next_plan_s = now_s + period_s
            if goal is None:
                self._publish_path(np.zeros((0, 2)), "")
                continue
            if xy is None or not self._localised.is_set():
                # No fresh leader pose, or not yet localised in the kept map (the pose is
                # not in its frame): let the plan age, the leader slows and stops.
                continue
            grid = snapshot if snapshot is not None else GridExport(
                data=np.full((1, 1), -1, dtype=np.int8), origin_xy_m=(xy[0], xy[1]),
                resolution_m=self.settings.mapper.resolution_m)
            result = self._planner.plan(grid, xy, (goal.x_m, goal.y_m))
            with self._lock:
                self._stats.plan_time_max_s = max(self._stats.plan_time_max_s,
                                                  result.plan_time_s)
            if result.ok:
                failing_since_s = None
                self._publish_path(result.path_xy_m, goal.name)
                continue
            with self._lock:
                self._stats.plan_failures += 1
            self._publish_path(np.zeros((0, 2)), goal.name)
            failing_since_s = now_s if failing_since_s is None else failing_since_s
            if now_s - failing_since_s >= ps.unreachable_after_s:
                self._advance(goal, GoalState.UNREACHABLE, result.reason)
                failing_since_s = None
                next_plan_s = 0.0

    def _path_blocked(self, snapshot: GridExport, xy: tuple[float, float] | None) -> bool:
        with self._lock:
            path = self._path_xy
        if len(path) < 2:
            return False
        start = 0
        if xy is not None:
            start = int(np.argmin(np.hypot(path[:, 0] - xy[0], path[:, 1] - xy[1])))
        ps = self.settings.planner
        return is_path_blocked(path, snapshot, clearance_m=ps.robot_radius_m,
                               from_index=start, lookahead_m=ps.blocked_lookahead_m)

    def _active_goal(self) -> Goal | None:
        with self._lock:
            if self._goal_index < len(self._goals):
                return self._goals[self._goal_index]
            return None

    def _announce_active(self) -> None:
        goal = self._active_goal()
        if goal is not None:
            self._report(goal.name, GoalState.ACTIVE, "")

    def _advance(self, goal: Goal, state: GoalState, reason: str) -> None:
        with self._lock:
            if self._goal_index < len(self._goals) and self._goals[self._goal_index] is goal:
                self._goal_index += 1
            self._path_xy = np.zeros((0, 2))
        self._report(goal.name, state, reason)
        if state is GoalState.UNREACHABLE:
            log.warning("goal %s unreachable: %s", goal.name, reason)
        else:
            log.info("goal %s %s", goal.name, state.value)
        self._announce_active()

    def _report(self, name: str, state: GoalState, reason: str) -> None:
        with self._lock:
            self._stats.goal_events.append((name, state.value, reason))
        self._bus.publish(self._status_key, GoalStatus(
            goal_name=name[:64], state=state, reason=reason[:256], sender=self._bus.node_id))

    def _publish_path(self, path_xy: np.ndarray, goal_name: str) -> None:
        poses = []
        n = len(path_xy)
        for i in range(n):
            j = min(i + 1, n - 1)
            k = i if j != i else max(i - 1, 0)
            dx, dy = path_xy[j] - path_xy[k]
            yaw = math.atan2(dy, dx) if (dx or dy) else 0.0
            poses.append(Pose2D(x_m=float(path_xy[i, 0]), y_m=float(path_xy[i, 1]), yaw_rad=yaw))
        with self._lock:
            self._path_xy = np.asarray(path_xy, dtype=np.float64).reshape(-1, 2)
            self._stats.plans_published += 1
            seq = self._stats.plans_published
        self._bus.publish(self._plan_key, Path(poses=tuple(poses), goal_name=goal_name[:64],
                                               seq=seq % 2**32, sender=self._bus.node_id))


def request_map_save(bus: Bus, fleet: str, folder: PathType, *, overwrite: bool = False,
                     timeout_s: float = 30.0) -> str:
    """Ask the offboard service on ``bus`` to write its map into ``folder`` (a kept map).

    Returns the folder it wrote. Raises:
        MapperError: no service answered within ``timeout_s``, or it could not save (its
            reason is the message).
    """
    key = fleet_key(fleet, "offboard/map_save")
    selector = f"{key}?path={quote(str(folder.resolve()), safe='/')}"
    if overwrite:
        selector += ";overwrite=1"
    replies = bus.query(selector, GoalStatus, timeout_s=timeout_s)
    if not replies:
        raise MapperError(f"no answer on {key} within {timeout_s:g} s: is `convoy offboard` "
                          f"running for fleet {fleet!r}?")
    reply = replies[-1]
    if reply.state is not GoalState.REACHED:
        raise MapperError(f"the offboard service did not save the map: {reply.reason}")
    return reply.reason


def run_offboard(settings: OffboardSettings, *, stop: threading.Event,
                 bus: Bus | None = None) -> OffboardStats:
    """The ``convoy offboard`` process: run the service until ``stop`` is set.

    Opens a Zenoh session from ``settings.zenoh`` unless ``bus`` is given (then it is used and
    left open). Returns the final counters.

    Raises:
        BusError: the Zenoh session cannot be opened.
        MapperError: kiss-icp is not installed.
        SavedMapError: the kept map (``map``) cannot be read.
    """
    if settings.map is not None:
        load_saved_map(settings.map)  # a broken kept map is named before the bus is opened
    own_bus = bus is None
    if bus is None:
        from convoy_runtime.engine.bus.zenoh_bus import ZenohBus

        bus = ZenohBus(settings.zenoh, node_id="offboard")
    try:
        service = OffboardService(settings, bus=bus)
        service.start()
        try:
            while not stop.wait(0.2):
                pass
        finally:
            service.close()
        stats = service.stats
        log.info("offboard stopped: %d scans mapped (%d skipped), %d plans, %d grids",
                 stats.scans_processed, stats.scans_skipped, stats.plans_published,
                 stats.grids_published)
        return stats
    finally:
        if own_bus:
            bus.close()
