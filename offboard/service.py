"""The offboard service (``convoy offboard``): maps the leader's scans and plans its path.

The shell around the pure cores :class:`offboard.mapping_core.MappingCore` (registration,
grid, pose graph, kept maps) and :class:`offboard.planner.Planner`:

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

- **Kept maps.** With ``map = PATH`` the service starts in a kept map
  (:mod:`offboard.saved_map`): its grid is published and planned on before the first scan,
  and until the leader is localised in it (:class:`MappingCore`) the plan is an empty path. A query
  on ``offboard/map_save?path=P`` (``convoy map save``, :func:`request_map_save`) makes the
  mapper thread write the map as a kept-map folder, between two scans.

A liveliness token on ``offboard/alive`` tells the leader the service is up. Everything is
stopped and joined by :meth:`OffboardService.close`; :func:`run_offboard` is the process.

Size: over 600 lines because the two threads and the transport callbacks share one lock and the
state it guards (snapshot, goals, path, counters, save requests); the pure parts live in
their own modules, and the planner thread would be the next to move out with its state.
``MappingCore``, ``LocalisationError`` and ``scan_points_xy`` are re-exported from
:mod:`offboard.mapping_core`.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path as PathType
from typing import Any
from urllib.parse import quote, unquote

import numpy as np

from convoy_runtime.engine.bus import Bus, LatestChannel, Received, RingChannel, Subscription
from offboard.grid import GridError, GridExport
from offboard.mapper import MapperError
from offboard.mapping_core import LocalisationError, MappingCore, scan_points_xy
from offboard.planner import Planner, PlannerConfig, is_path_blocked
from offboard.saved_map import SavedMapError, load_saved_map, save_map
from offboard.settings import OffboardSettings
from protocols.keys import fleet_key, robot_key
from protocols.messages import (
    Goal,
    GoalList,
    GoalState,
    GoalStatus,
    LaserScan,
    MapCorrection,
    MapSaveReply,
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


@dataclass(eq=False)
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
        self._ring = bus.subscribe_ring(self._scan_key, LaserScan,
                                        self.settings.mapper.ring_capacity)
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
            stats = self._stats
            dropped = 0 if self._ring is None else self._ring.dropped
            return replace(stats, goal_events=list(stats.goal_events),
                           localisation=dict(stats.localisation),
                           scans_skipped=stats.scans_skipped + dropped)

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

    def _on_save_query(self, key: str,
                       params: dict[str, str]) -> list[tuple[str, MapSaveReply]]:
        """``offboard/map_save?path=P[;overwrite=1]``: the mapper thread writes the map."""
        path = unquote(params.get("path", ""))
        if not path or not PathType(path).is_absolute():
            return [(self._save_key, self._save_reply(path, f"the folder must be an absolute "
                                                            f"path, got {path!r}"))]
        request = _SaveRequest(PathType(path), params.get("overwrite", "") in ("1", "true"))
        with self._lock:
            self._save_requests.append(request)
        if not request.done.wait(_SAVE_TIMEOUT_S):
            with self._lock:
                if request in self._save_requests:  # not started: it will not be
                    self._save_requests.remove(request)
            return [(self._save_key, self._save_reply(path, "the mapper did not save within "
                                                            f"{_SAVE_TIMEOUT_S:g} s"))]
        return [(self._save_key, self._save_reply(str(request.path), request.error))]

    def _save_reply(self, folder: str, error: str) -> MapSaveReply:
        """The reply: written to ``folder`` when ``error`` is empty, else not, and why."""
        return MapSaveReply(ok=not error, folder=folder[:4096], reason=error[:256],
                            sender=self._bus.node_id)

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
            if not self.core.localised:
                self._localised.clear()  # lost: no plan until it is found again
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
                    "attempts": self.core.localisation_attempts,
                    "times_lost": self.core.times_lost}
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
            if not self._localised.is_set():
                # Not yet localised in the kept map (the pose is not in its frame): an empty
                # path, so the leader stands still but stays supervised while the search goes
                # on (it may take longer than the leader's planner silence limit).
                self._publish_path(np.zeros((0, 2)), goal.name)
                continue
            if xy is None:
                # No fresh leader pose: let the plan age, the leader slows and stops.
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
    replies = bus.query(selector, MapSaveReply, timeout_s=timeout_s)
    if not replies:
        raise MapperError(f"no answer on {key} within {timeout_s:g} s: is `convoy offboard` "
                          f"running for fleet {fleet!r}?")
    reply = replies[-1]
    if not reply.ok:
        raise MapperError(f"the offboard service did not save the map: {reply.reason}")
    return reply.folder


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

        bus = ZenohBus(settings.zenoh, node_id="offboard", stop=stop)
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
