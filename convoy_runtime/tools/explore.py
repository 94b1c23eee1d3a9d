"""``convoy demo --explore``: the paper's experiment A with the convoy behind the leader.

The fleet comes from the shared launcher (:mod:`convoy_runtime.tools.launch`): router, world (the
unknown ``room`` map, or another with a ``[start]``, e.g. ``office``
(:attr:`ExploreOptions.map_name`, ``--world``); the leader carries a virtual URG-04LX), the
offboard service (mapper + planner) and one agent per robot, as separate processes on
loopback. The leader's source is
``planner``: it tracks the offboard path while the operator's goals A, B, C, D (the map's
``[[goal]]`` entries) are sent once the convoy is up; the followers keep the convoy behind it.
The run ends when every goal is reported reached or unreachable (or at the time cap). It
writes, in the output folder, ``report.json`` (the convoy report plus ``goals_reached``,
``goal_events``, ``map_distance_errors``, ``mapper``), ``map.png``: the last occupancy grid
with every robot's ground-truth path and the goals, like the paper's Fig. 8, and that grid as
``map.pgm`` + ``map.yaml`` for ROS map_server (:mod:`offboard.ros_map`), and the kept map
(``convoy map save``) as ``kept-map/``. With ``--map SAVED`` (:attr:`ExploreOptions.kept_map`)
the offboard service starts in that kept map, localise-only: the goals are planned on the
whole room at once, nothing is explored; ``report.json``'s ``run`` compares the runs
(``goals_s`` from the goals sent to the last one settled, ``leader_distance_m``,
``replans_blocked``, ``first_map_known_m2`` and ``last_map_known_m2``: the known area of the
first grid the run saw and of the last). ``mapper``'s ``leader_pose_error_rms_m`` / ``_max_m``
compare each of the leader's estimates with the ground truth at the estimate's time stamp.

Entry point: :func:`run_explore` (``convoy demo --explore`` calls it).
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

from convoy_runtime.engine.errors import ConfigError
from convoy_runtime.tools.demo import (
    DEMO_ROUTER_PORT,
    DemoRecording,
    _progress_line,
    _settings,
    _table,
    endpoint_line,
    write_demo_page,
)
from convoy_runtime.tools.launch import ROBOT_RADIUS_M, Fleet, FleetOptions, FleetView, plan_fleet
from convoy_runtime.tools.report import Track, build_report, write_report
from convoy_runtime.tools.report import plot_map as report_plot_map
from convoy_runtime.tools.sim.world_map import WorldMap, load_map, shipped_maps
from protocols.keys import fleet_key, robot_key, sim_truth_key
from protocols.messages import (
    GoalList,
    GoalState,
    GoalStatus,
    GroundTruth,
    OccupancyGrid,
    PoseEstimate,
    RobotState,
)

__all__ = ["ExploreOptions", "map_distance_errors", "plot_map", "run_explore"]

log = logging.getLogger(__name__)

_SETTLED_S = 4.0
"""After the last goal is settled the convoy keeps running this long (the followers close up)."""


@dataclass
class ExploreOptions:
    """What ``convoy demo --explore`` runs."""

    followers: int = 4
    out_dir: Path | None = None
    fleet: str = "demo"
    map_name: str = "room"
    """The world: a shipped map (``room``, ``office``) or a map file's path."""
    goals: tuple[str, ...] = ("A", "B", "C", "D")
    start_xy_m: tuple[float, float] | None = None
    """The leader's start (heading +x); None: the map's ``[start]``."""
    spacing_m: float = 0.45
    delay_s: float = 2.0
    cruise_mps: float = 0.2
    controller: str = "default"
    seed: int = 0
    max_duration_s: float = 240.0
    headless: bool = True
    """No live table; a progress line every 5 s."""
    router_port: int | None = DEMO_ROUTER_PORT
    """The router's port when free, else a free one."""
    record: bool = False
    """Record the whole run into ``<out>/run.mcap``."""
    kept_map: Path | None = None
    """A kept map (``convoy map save``, or ``<out>/kept-map`` of an earlier run): the offboard
    service localises the leader in it (``mode = "localize"``) and plans on it at once."""
    kept_map_start_known: bool = True
    """With ``kept_map``: the service is told the leader's start pose; False: it finds it by
    the global search."""
    save_map: bool = True
    """Without ``kept_map``: keep the map at the end of the run in ``<out>/kept-map``."""

    def world_map(self) -> WorldMap:
        """The world's map (:attr:`map_name`)."""
        return load_map(shipped_maps().get(self.map_name, Path(self.map_name)))

    def start(self) -> tuple[float, float]:
        """Where the leader starts: :attr:`start_xy_m`, else the map's ``[start]``.

        Raises:
            ConfigError: neither is given.
        """
        if self.start_xy_m is not None:
            return self.start_xy_m
        world_map = self.world_map()
        if world_map.start_xy_m is None:
            raise ConfigError(f"map {world_map.source} has no start table (x_m, y_m: where "
                              "the explore demo's leader starts, docs/world.md)")
        return world_map.start_xy_m

    def offboard_overrides(self) -> dict[str, Any]:
        """The offboard service's config beyond the fleet's: the kept map, if any."""
        if self.kept_map is None:
            return {}
        out: dict[str, Any] = {"map": str(self.kept_map.resolve()), "mode": "localize"}
        if self.kept_map_start_known:
            x_m, y_m = self.start()
            out["start_pose"] = [x_m, y_m, 0.0]
        return out

    def fleet_options(self) -> FleetOptions:
        """The fleet this demo starts: the leader with a scanner tracking the planner, the
        offboard service, the followers behind on a straight line."""
        start_x_m, start_y_m = self.start()
        return FleetOptions(
            offboard_overrides=self.offboard_overrides(),
            followers=self.followers, controller=self.controller, delay_s=self.delay_s,
            fleet=self.fleet, seed=self.seed, map_file=self.map_name,
            start_x_m=start_x_m, start_y_m=start_y_m,
            spacing_m=self.spacing_m, lidar=True, offboard=True,
            robot_overrides={"r0": {"leader": {"source": "planner",
                                               "cruise_mps": self.cruise_mps}}},
            router_port=self.router_port)


@dataclass
class _GoalView:
    """What explore watches beyond the fleet view: goal status, the map, the leader's
    estimate against its ground truth (updated from transport threads)."""

    fleet: FleetView
    leader: str
    lock: threading.Lock = field(default_factory=threading.Lock)
    goal_events: list[tuple[str, str, str]] = field(default_factory=list)
    """(goal name, state, reason) in arrival order."""
    grid: OccupancyGrid | None = None
    leader_poses: list[tuple[int, float, float]] = field(default_factory=list)
    """The leader's estimates: (stamp_ns, x_m, y_m)."""
    leader_truth: list[tuple[int, float, float]] = field(default_factory=list)
    """The leader's ground truth: (stamp_ns, x_m, y_m)."""
    goals_sent_s: float | None = None
    """Monotonic time the goals went out."""
    settled_s: float | None = None
    """Monotonic time the last goal was settled."""

    def on_goal(self, rec: Any) -> None:
        m: GoalStatus = rec.msg
        with self.lock:
            self.goal_events.append((m.goal_name, m.state.value, m.reason))

    first_grid: OccupancyGrid | None = None
    """The first grid seen: what the planner started on."""

    def on_grid(self, rec: Any) -> None:
        with self.lock:
            self.grid = rec.msg
            self.first_grid = self.first_grid or rec.msg

    def on_leader_pose(self, rec: Any) -> None:
        m: PoseEstimate = rec.msg
        with self.lock:
            self.leader_poses.append((m.stamp_ns, m.pose.x_m, m.pose.y_m))

    def on_leader_truth(self, rec: Any) -> None:
        m: GroundTruth = rec.msg
        with self.lock:
            self.leader_truth.append((m.stamp_ns, m.pose.x_m, m.pose.y_m))

    def pose_errors_m(self) -> list[float]:
        """The leader's position error: each estimate against the ground truth at the
        estimate's own time stamp (both the machine's wall clock), interpolated between truth
        samples; estimates outside the truth's time span are left out. Matched by stamp, not
        by arrival, so late delivery on a loaded machine is not counted as error."""
        import numpy as np

        with self.lock:
            poses = np.asarray(self.leader_poses, dtype=np.float64).reshape(-1, 3)
            truth = np.asarray(sorted(self.leader_truth), dtype=np.float64).reshape(-1, 3)
        if len(truth) < 2 or not len(poses):
            return []
        t0 = truth[0, 0]
        tt, tp = truth[:, 0] - t0, poses[:, 0] - t0
        inside = (tp >= tt[0]) & (tp <= tt[-1])
        x = np.interp(tp[inside], tt, truth[:, 1])
        y = np.interp(tp[inside], tt, truth[:, 2])
        return np.hypot(poses[inside, 1] - x, poses[inside, 2] - y).tolist()

    def settled(self) -> set[str]:
        """Goals reported reached or unreachable."""
        final = (GoalState.REACHED.value, GoalState.UNREACHABLE.value)
        with self.lock:
            return {name for name, state, _ in self.goal_events if state in final}


def _grid_arrays(grid: OccupancyGrid) -> Any:
    import numpy as np

    return np.frombuffer(grid.cells, dtype=np.int8).reshape(grid.height, grid.width)


def _known_m2(grid: OccupancyGrid | None) -> float | None:
    """The area of the grid's known cells (free or occupied), m²."""
    if grid is None:
        return None
    known = int((_grid_arrays(grid) >= 0).sum())
    return round(known * grid.resolution_m ** 2, 2)


def map_distance_errors(grid: OccupancyGrid, world_map: WorldMap) -> dict[str, dict[str, Any]]:
    """The map's ``[[measure]]`` segments measured on ``grid`` against their true lengths.

    Returns name → ``{true_m, measured_m, error_m, error_pct}`` (None where a wall was not
    found along the segment).
    """
    import numpy as np

    from offboard.grid import GridMap

    data = _grid_arrays(grid).astype(np.float32)
    known = data >= 0
    p = np.clip(data / 100.0, 0.01, 0.99)
    grid_core = GridMap(resolution_m=grid.resolution_m, initial_size_m=grid.resolution_m)
    grid_core.origin_xy_m = (grid.origin_x_m, grid.origin_y_m)
    grid_core.log_odds = np.where(known, np.log(p / (1.0 - p)), 0.0).astype(np.float32)
    grid_core.known = known
    out: dict[str, dict[str, Any]] = {}
    for m in world_map.measures:
        measured = grid_core.measure_distance_m((m.x1_m, m.y1_m), (m.x2_m, m.y2_m))
        if measured is None:
            out[m.name] = {"true_m": m.true_length_m, "measured_m": None, "error_m": None,
                           "error_pct": None}
            continue
        err = measured - m.true_length_m
        out[m.name] = {"true_m": m.true_length_m, "measured_m": round(measured, 4),
                       "error_m": round(err, 4),
                       "error_pct": round(100.0 * abs(err) / m.true_length_m, 3)}
    return out


def plot_map(grid: OccupancyGrid | None, tracks: dict[str, Track], order: list[str],
             world_map: WorldMap, goals: list[str], goal_states: dict[str, str],
             path: Path) -> Path:
    """The grid (grey unknown, white free, black occupied), every robot's path, the goals by
    their last state and the followers' cross-track error (:func:`convoy_runtime.tools.report.plot_map`
    framed on the map's bounds)."""
    return report_plot_map(grid, tracks, order, path,
                           goals=[world_map.goal(name) for name in goals],
                           goal_states=goal_states, bounds_m=world_map.bounds_m(),
                           title="Explore: map built by the leader, paths of the convoy, goals")


def run_explore(opts: ExploreOptions, *, stop: threading.Event) -> dict[str, Any]:
    """Run the explore demo until every goal is settled, the cap, or ``stop``; returns the
    report (also written as ``report.json``, with ``map.png``, in the output folder).

    Raises:
        ConfigError: the world's map is missing or broken, has no ``[start]`` (and none is
            given) or lacks one of the goals; nothing was started.
        RuntimeError: a process did not come up (its log is named).
    """
    from rich.console import Console
    from rich.live import Live

    console = Console()
    out_dir = opts.out_dir or Path.cwd() / f"convoy-explore-{datetime.now():%Y%m%d-%H%M%S}"
    world_map = opts.world_map()
    opts.start()  # a world without a [start] is named here, before any process
    known = [g.name for g in world_map.goals]
    missing = [name for name in opts.goals if name not in known]
    if missing:
        raise ConfigError(f"map {world_map.source} has no goal {', '.join(missing)} (its goals: "
                          f"{', '.join(known) or 'none'})")
    if opts.kept_map is not None:
        from offboard.saved_map import load_saved_map

        load_saved_map(opts.kept_map)  # a broken kept map is named here, before any process
    goal_list = GoalList(goals=tuple(world_map.goal(n) for n in opts.goals), sender="operator")
    plan = plan_fleet(opts.fleet_options(), out_dir)
    ids = plan.robot_ids
    console.print(endpoint_line(plan, "convoy demo --explore"), highlight=False, markup=False,
                  soft_wrap=True)
    console.print(f"[bold]convoy demo --explore[/]: leader + {opts.followers} followers in the "
                  f"unknown '{world_map.name}', goals {' '.join(opts.goals)}; output in {out_dir}")
    recording = DemoRecording(out_dir, opts.fleet) if opts.record else None
    fleet = Fleet(plan, on_bus=recording.attach if recording is not None else None)
    seen = _GoalView(fleet.view, ids[0])
    started = time.monotonic()
    display = None
    try:
        fleet.start(stop=stop)
        f = opts.fleet
        fleet.bus.subscribe(fleet_key(f, "goal_status"), GoalStatus, seen.on_goal)
        fleet.bus.subscribe(fleet_key(f, "map"), OccupancyGrid, seen.on_grid)
        fleet.bus.subscribe(robot_key(f, ids[0], "pose"), PoseEstimate, seen.on_leader_pose)
        fleet.bus.subscribe(sim_truth_key(f, ids[0]), GroundTruth, seen.on_leader_truth)
        display = None if opts.headless else Live(console=console, refresh_per_second=4)
        if display is not None:
            display.start()
        _drive(opts, fleet, seen, goal_list, display, console, stop, started)
        if opts.kept_map is None and opts.save_map and "offboard" not in fleet.dead():
            _keep_map(fleet, opts.fleet, out_dir / "kept-map", console)
    finally:
        if display is not None:
            display.stop()
        fleet.close()
        recorded = recording.close() if recording is not None else {}
    report = _finish(opts, ids, fleet.view, seen, world_map, out_dir, plan.offboard_stats_file,
                     time.monotonic() - started)
    run = report["run"]
    loc = report["mapper"].get("localisation") or {}
    console.print(
        f"goals {' '.join(report['goals_reached']) or 'none'} reached"
        + (f" in {run['goals_s']:.1f} s" if run["goals_s"] is not None else "")
        + (f"; the leader drove {run['leader_distance_m']:.2f} m"
           if run["leader_distance_m"] is not None else "")
        + f"; {run['replans_blocked']} replans for newly seen obstacles"
        + (f"; planning started on {run['first_map_known_m2']:.1f} m² of known map (at the end "
           f"{run['last_map_known_m2']:.1f} m²)" if run["first_map_known_m2"] is not None
           else "")
        + (f"; in the kept map {run['kept_map']}" if run["kept_map"] else "")
        + (f", localised at {100 * loc['score']:.0f} % of a scan after {loc['attempts']} "
           f"attempt(s)" if loc else "")
        + (f"; leader pose error {report['mapper']['leader_pose_error_rms_m']:.3f} m RMS"
           if "leader_pose_error_rms_m" in report["mapper"] else ""),
        highlight=False, markup=False, soft_wrap=True)
    figures = [out_dir / "map.png"] if (out_dir / "map.png").exists() else []
    page = write_demo_page(report, plan, figures, recorded,
                           title=f"convoy demo --explore — {out_dir.name}",
                           settings=_settings(opts))
    console.print(f"report: {page} ({out_dir / 'report.json'})", soft_wrap=True)
    return report


def _keep_map(fleet: Fleet, fleet_id: str, folder: Path, console: Any) -> None:
    """Ask the offboard service to keep its map in ``folder`` (as ``convoy map save``)."""
    from offboard.service import request_map_save
    from protocols.errors import ConvoyError

    try:
        written = request_map_save(fleet.bus, fleet_id, folder, overwrite=True, timeout_s=30.0)
    except ConvoyError as exc:
        log.warning("the map was not kept: %s", exc)
        return
    console.print(f"map kept in {written} (run again with --map {written})", soft_wrap=True,
                  highlight=False, markup=False)


def _drive(opts: ExploreOptions, fleet: Fleet, seen: _GoalView, goal_list: GoalList,
           display: Any, console: Any, stop: threading.Event, started: float) -> None:
    """Keep the topology published, send the goals once the convoy is up, watch for the end."""
    ids = fleet.plan.robot_ids
    ready = {RobotState.READY.value, RobotState.RUNNING.value}
    goals_sent = False
    settled_s: float | None = None
    last_topology = last_print = 0.0
    while not stop.is_set():
        now = time.monotonic()
        if now - last_topology >= 1.0:
            fleet.publish_topology()
            last_topology = now
        dead = fleet.dead()
        if dead:
            log.error("process(es) %s exited; see %s", ", ".join(dead), fleet.group.log_dir)
            return
        states = fleet.view.states()
        done = seen.settled()
        if not goals_sent and len(states) == len(ids) and set(states.values()) <= ready:
            fleet.bus.publish(fleet_key(opts.fleet, "goals"), goal_list)
            goals_sent = True
            seen.goals_sent_s = now
            log.info("goals sent: %s", " ".join(opts.goals))
        if goals_sent and set(opts.goals) <= done:
            settled_s = settled_s or now
            seen.settled_s = settled_s
            if now - settled_s > _SETTLED_S:
                return
        if now - started > opts.max_duration_s:
            log.warning("time cap reached")
            return
        phase = (f"exploring (settled: {' '.join(sorted(done)) or 'none'})" if goals_sent
                 else "waiting for the convoy")
        if display is not None:
            display.update(_table(fleet.view, ids, now - started, phase, console.width))
        elif now - last_print >= 5.0:
            console.print(_progress_line(fleet.view, ids, now - started, phase),
                          highlight=False, soft_wrap=True)
            last_print = now
        stop.wait(0.25)


def _finish(opts: ExploreOptions, ids: list[str], view: FleetView, seen: _GoalView,
            world_map: WorldMap, out_dir: Path, stats_path: Path | None,
            duration_s: float) -> dict[str, Any]:
    tracks = view.snapshot()
    with view.lock:
        collisions = len(view.collisions)
    with seen.lock:
        events = list(seen.goal_events)
        grid = seen.grid
        first_grid = seen.first_grid
    errors_m = seen.pose_errors_m()
    reached = [name for name, state, _ in events if state == GoalState.REACHED.value]
    mapper: dict[str, Any] = {}
    if stats_path is not None and stats_path.exists():
        stats = json.loads(stats_path.read_text())
        mapper = {k: stats[k] for k in ("scans_processed", "scans_skipped", "scans_rejected",
                                        "scans_unlocalised", "corrections_published",
                                        "grids_published", "plans_published",
                                        "replans_blocked", "localisation")}
        if stats["scans_processed"]:
            mapper["mapper_ms_per_scan"] = round(
                1000.0 * stats["mapper_time_s"] / stats["scans_processed"], 2)
        mapper["plan_time_max_ms"] = round(1000.0 * stats["plan_time_max_s"], 1)
    if errors_m:
        mapper["leader_pose_error_rms_m"] = round(
            math.sqrt(sum(e * e for e in errors_m) / len(errors_m)), 4)
        mapper["leader_pose_error_max_m"] = round(max(errors_m), 4)
    distance_errors = map_distance_errors(grid, world_map) if grid is not None else {}
    goals_s = (round(seen.settled_s - seen.goals_sent_s, 2)
               if seen.settled_s is not None and seen.goals_sent_s is not None else None)
    leader_m = (round(tracks[ids[0]].distance_m, 3)
                if ids[0] in tracks and tracks[ids[0]].t_s else None)
    run = {"kept_map": str(opts.kept_map) if opts.kept_map is not None else None,
           "goals_s": goals_s, "leader_distance_m": leader_m,
           "replans_blocked": mapper.get("replans_blocked"),
           "plans_published": mapper.get("plans_published"),
           "first_map_known_m2": _known_m2(first_grid), "last_map_known_m2": _known_m2(grid)}
    report = build_report(
        tracks, ids, radius_m=ROBOT_RADIUS_M, collisions=collisions, duration_s=duration_s,
        extra={"demo": "explore", "map": world_map.name, "fleet": opts.fleet,
               "delay_s": opts.delay_s, "controller": opts.controller,
               "goals": list(opts.goals), "goals_reached": reached,
               "goal_events": [{"goal": n, "state": s, "reason": r} for n, s, r in events],
               "map_distance_errors": distance_errors, "mapper": mapper, "run": run},
    )
    write_report(report, out_dir)
    if grid is not None:
        from offboard.ros_map import write_ros_map

        write_ros_map(grid, out_dir / "map.yaml")  # map.pgm + map.yaml for ROS map_server
    try:
        last_state = {name: state for name, state, _ in events}
        plot_map(grid, tracks, ids, world_map, list(opts.goals), last_state,
                 out_dir / "map.png")
    except ImportError:
        log.warning("matplotlib is not installed: no map.png")
    return report
