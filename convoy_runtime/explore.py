"""``convoy demo --explore``: the paper's experiment A with the convoy behind the leader.

Router, world (the unknown ``room`` map; the leader carries a virtual URG-04LX), the offboard
service (mapper + planner) and one agent per robot run as separate processes on loopback. The
leader's source is ``planner``: it tracks the offboard path while the operator's goals A, B,
C, D (the map's ``[[goal]]`` entries) are sent once the convoy is up; the followers keep the
convoy behind it. The run ends when every goal is reported reached or unreachable (or at the
time cap). It writes, in the output folder, ``report.json`` (the convoy report plus
``goals_reached``, ``goal_events``, ``map_distance_errors``, ``mapper``) and ``map.png``: the
last occupancy grid with every robot's ground-truth path and the goals, like the paper's
Fig. 8.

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

from convoy_runtime.config import AgentSettings, _toml_value, dump_default_toml
from convoy_runtime.proc import ProcessGroup, free_tcp_port, python_command, wait_for_port
from convoy_runtime.report import Track, build_report, write_report
from convoy_runtime.sim.world_map import WorldMap, load_map, shipped_maps
from protocols.keys import fleet_key, robot_key, robot_wildcard, sim_events_key
from protocols.messages import (
    Column,
    ConvoyTopology,
    GoalList,
    GoalState,
    GoalStatus,
    GroundTruth,
    OccupancyGrid,
    PoseEstimate,
    RobotState,
    RobotStatus,
    SimEvent,
    SimEventKind,
)

__all__ = ["ExploreOptions", "map_distance_errors", "plot_map", "run_explore"]

log = logging.getLogger(__name__)

ROBOT_RADIUS_M = 0.08
"""As the plain demo: small two-wheel robots, 16 cm across."""


@dataclass
class ExploreOptions:
    """What ``convoy demo --explore`` runs."""

    followers: int = 4
    out_dir: Path | None = None
    fleet: str = "demo"
    map_name: str = "room"
    goals: tuple[str, ...] = ("A", "B", "C", "D")
    start_xy_m: tuple[float, float] = (2.4, 0.6)
    spacing_m: float = 0.45
    delay_s: float = 2.0
    cruise_mps: float = 0.2
    controller: str = "default"
    seed: int = 0
    max_duration_s: float = 170.0
    headless: bool = True


@dataclass
class _Seen:
    lock: threading.Lock = field(default_factory=threading.Lock)
    tracks: dict[str, Track] = field(default_factory=dict)
    status: dict[str, RobotStatus] = field(default_factory=dict)
    collisions: list[SimEvent] = field(default_factory=list)
    goal_events: list[tuple[float, str, str, str]] = field(default_factory=list)
    grid: OccupancyGrid | None = None
    leader_est: list[tuple[float, float, float]] = field(default_factory=list)
    truth_now: dict[str, tuple[float, float]] = field(default_factory=dict)
    pose_errors_m: list[float] = field(default_factory=list)

    def on_truth(self, rec: Any) -> None:
        m: GroundTruth = rec.msg
        with self.lock:
            track = self.tracks.setdefault(m.robot_id, Track(m.robot_id))
            if not track.t_s or m.sim_time_s > track.t_s[-1]:
                track.add(m.sim_time_s, m.pose.x_m, m.pose.y_m, m.pose.yaw_rad, m.twist.v_mps)
            self.truth_now[m.robot_id] = (m.pose.x_m, m.pose.y_m)

    def on_status(self, rec: Any) -> None:
        with self.lock:
            self.status[rec.msg.robot_id] = rec.msg

    def on_event(self, rec: Any) -> None:
        if rec.msg.kind in (SimEventKind.COLLISION_ROBOT, SimEventKind.COLLISION_WALL):
            with self.lock:
                self.collisions.append(rec.msg)

    def on_goal(self, rec: Any) -> None:
        m: GoalStatus = rec.msg
        with self.lock:
            self.goal_events.append((time.monotonic(), m.goal_name, m.state.value, m.reason))

    def on_grid(self, rec: Any) -> None:
        with self.lock:
            self.grid = rec.msg

    def leader_pose(self, leader: str) -> Any:
        def on_pose(rec: Any) -> None:
            m: PoseEstimate = rec.msg
            with self.lock:
                truth = self.truth_now.get(leader)
                if truth is not None:
                    self.pose_errors_m.append(math.hypot(m.pose.x_m - truth[0],
                                                         m.pose.y_m - truth[1]))
        return on_pose


def _world_toml(fields: dict[str, Any], robots: list[dict[str, Any]]) -> str:
    lines = [f"{k} = {_toml_value(v)}" for k, v in fields.items() if not isinstance(v, dict)]
    for section, values in fields.items():
        if isinstance(values, dict):
            lines.append(f"\n[{section}]")
            lines.extend(f"{k} = {_toml_value(v)}" for k, v in values.items())
    for robot in robots:
        lines.append("\n[[robots]]")
        lines.extend(f"{k} = {_toml_value(v)}" for k, v in robot.items())
    return "\n".join(lines) + "\n"


def _plan(opts: ExploreOptions, out_dir: Path) -> tuple[list[str], str, dict[str, Path]]:
    cfg = out_dir / "config"
    cfg.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    ids = [f"r{i}" for i in range(opts.followers + 1)]
    lidar_port = free_tcp_port()
    x0, y0 = opts.start_xy_m
    files: dict[str, Path] = {}
    robots = []
    for i, rid in enumerate(ids):
        port = free_tcp_port()
        x = round(x0 - i * opts.spacing_m, 4)
        robot: dict[str, Any] = {"id": rid, "x_m": x, "y_m": y0, "yaw_rad": 0.0,
                                 "arduino_port": port}
        agent: dict[str, Any] = {
            "fleet": opts.fleet, "robot_id": rid, "role": "leader" if i == 0 else "follower",
            "zenoh": {"connect": [endpoint]}, "serial": {"port": f"socket://127.0.0.1:{port}"},
            "geometry": {"radius_m": ROBOT_RADIUS_M},
            "control": {"controller": opts.controller, "delay_s": opts.delay_s},
            "initial_pose": {"x_m": x, "y_m": y0, "yaw_rad": 0.0},
        }
        if i == 0:
            robot.update({"lidar": True, "lidar_port": lidar_port})
            agent["lidar"] = {"port": f"socket://127.0.0.1:{lidar_port}"}
            agent["leader"] = {"source": "planner", "cruise_mps": opts.cruise_mps}
        robots.append(robot)
        files[rid] = cfg / f"{rid}.toml"
        files[rid].write_text(dump_default_toml(AgentSettings, overrides=agent))
    from offboard.settings import OffboardSettings

    files["offboard"] = cfg / "offboard.toml"
    files["offboard"].write_text(dump_default_toml(OffboardSettings, overrides={
        "fleet": opts.fleet, "leader": ids[0], "zenoh": {"connect": [endpoint]},
        "planner": {"robot_radius_m": ROBOT_RADIUS_M + 0.02}}))
    files["world"] = cfg / "world.toml"
    files["world"].write_text(_world_toml(
        {"fleet": opts.fleet, "map_file": opts.map_name, "seed": opts.seed,
         "zenoh": {"connect": [endpoint]}, "geometry": {"radius_m": ROBOT_RADIUS_M}}, robots))
    return ids, endpoint, files


def _grid_arrays(grid: OccupancyGrid) -> Any:
    import numpy as np

    return np.frombuffer(grid.cells, dtype=np.int8).reshape(grid.height, grid.width)


def map_distance_errors(grid: OccupancyGrid, world_map: WorldMap) -> dict[str, dict[str, Any]]:
    """The map's ``[[measure]]`` segments measured on ``grid`` against their true lengths.

    Returns name → ``{true_m, measured_m, error_m, error_pct}`` (None where a wall was not
    found along the segment).
    """
    import numpy as np

    from offboard.grid import OccupancyGrid as LogOddsGrid

    data = _grid_arrays(grid).astype(np.float32)
    known = data >= 0
    p = np.clip(data / 100.0, 0.01, 0.99)
    grid_core = LogOddsGrid(resolution_m=grid.resolution_m, initial_size_m=grid.resolution_m)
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
             world_map: WorldMap, goals: list[str], reached: list[str], path: Path) -> Path:
    """The grid (grey unknown, white free, black occupied), every robot's path and the goals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(7.5, 6.5), dpi=110)
    if grid is not None and grid.width and grid.height:
        data = _grid_arrays(grid).astype(np.float32)
        shade = np.where(data < 0, 0.75, 1.0 - data / 100.0)
        extent = (grid.origin_x_m, grid.origin_x_m + grid.width * grid.resolution_m,
                  grid.origin_y_m, grid.origin_y_m + grid.height * grid.resolution_m)
        ax.imshow(shade, origin="lower", extent=extent, cmap="gray", vmin=0.0, vmax=1.0,
                  interpolation="nearest")
    for i, rid in enumerate(order):
        track = tracks.get(rid)
        if track is None or not track.t_s:
            continue
        ax.plot(track.x_m, track.y_m, lw=2.0 if i == 0 else 1.0,
                label=f"{rid} ({'leader' if i == 0 else 'follower'})")
    for name in goals:
        g = world_map.goal(name)
        ok = name in reached
        ax.plot(g.x_m, g.y_m, marker="*", ms=14, color="tab:green" if ok else "tab:red")
        ax.annotate(name, (g.x_m, g.y_m), xytext=(6, 6), textcoords="offset points",
                    fontsize=12, weight="bold")
    bounds = world_map.bounds_m()
    if bounds is not None:
        ax.set_xlim(bounds[0] - 0.5, bounds[2] + 0.5)
        ax.set_ylim(bounds[1] - 0.5, bounds[3] + 0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("Explore: map built by the leader, paths of the convoy, goals")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def run_explore(opts: ExploreOptions, *, stop: threading.Event) -> dict[str, Any]:
    """Run the explore demo until every goal is settled, the cap, or ``stop``; returns the
    report (also written as ``report.json``, with ``map.png``, in the output folder).

    Raises:
        RuntimeError: a process did not come up (its log is named).
    """
    from convoy_runtime.bus.zenoh_bus import ZenohBus
    from convoy_runtime.config import ZenohSettings

    out_dir = opts.out_dir or Path.cwd() / f"convoy-explore-{datetime.now():%Y%m%d-%H%M%S}"
    out_dir.mkdir(parents=True, exist_ok=True)
    world_map = load_map(shipped_maps().get(opts.map_name, Path(opts.map_name)))
    goal_list = GoalList(goals=tuple(world_map.goal(n) for n in opts.goals), sender="operator")
    ids, endpoint, files = _plan(opts, out_dir)
    seen = _Seen()
    group = ProcessGroup(log_dir=out_dir / "logs")
    bus = None
    started = time.monotonic()
    goals_sent_s: float | None = None
    stats_path = out_dir / "offboard-stats.json"
    try:
        port = int(endpoint.rsplit(":", 1)[1])
        group.start("router", python_command("convoy_runtime.cli", "router", "--listen",
                                             endpoint))
        if not wait_for_port("127.0.0.1", port, timeout_s=15.0):
            raise RuntimeError(f"the router did not come up; see {group.log_dir}/router.log")
        bus = ZenohBus(ZenohSettings(connect=[endpoint]), node_id="explore")
        f = opts.fleet
        bus.subscribe(f"convoy/@v1/{f}/sim/truth/*", GroundTruth, seen.on_truth)
        bus.subscribe(robot_wildcard(f, "status"), RobotStatus, seen.on_status)
        bus.subscribe(sim_events_key(f), SimEvent, seen.on_event)
        bus.subscribe(fleet_key(f, "goal_status"), GoalStatus, seen.on_goal)
        bus.subscribe(fleet_key(f, "map"), OccupancyGrid, seen.on_grid)
        bus.subscribe(robot_key(f, ids[0], "pose"), PoseEstimate, seen.leader_pose(ids[0]))
        group.start("world", python_command("convoy_runtime.cli", "world", "--config",
                                            str(files["world"])))
        _wait_present(bus, fleet_key(f, "world/alive"), group, stop, "world")
        group.start("offboard", python_command("convoy_runtime.cli", "offboard", "--config",
                                               str(files["offboard"]), "--stats-out",
                                               str(stats_path)))
        _wait_present(bus, fleet_key(f, "offboard/alive"), group, stop, "offboard")
        for rid in reversed(ids):
            group.start(rid, python_command("robots.agent", "--config", str(files[rid])))
        topology = ConvoyTopology(version=1, columns=(Column(convoy_id="main",
                                                             robots=tuple(ids)),),
                                  sender="explore")
        last_topology = 0.0
        last_print = 0.0
        settled_s: float | None = None
        while not stop.is_set():
            now = time.monotonic()
            if now - last_topology >= 1.0:
                bus.publish(fleet_key(f, "topology"), topology)
                last_topology = now
            if [c.name for c in group.children if not c.alive]:
                log.error("a process exited; see %s", group.log_dir)
                break
            with seen.lock:
                states = {r: seen.status[r].state for r in ids if r in seen.status}
                done = {name for _, name, state, _ in seen.goal_events
                        if state in (GoalState.REACHED.value, GoalState.UNREACHABLE.value)}
            if goals_sent_s is None and len(states) == len(ids) and all(
                    s in (RobotState.READY, RobotState.RUNNING) for s in states.values()):
                bus.publish(fleet_key(f, "goals"), goal_list)
                goals_sent_s = now
                log.info("goals sent: %s", " ".join(opts.goals))
            if goals_sent_s is not None and set(opts.goals) <= done:
                settled_s = settled_s or now
                if now - settled_s > 4.0:
                    break
            if now - started > opts.max_duration_s:
                log.warning("time cap reached")
                break
            if now - last_print > 5.0:
                last_print = now
                print(f"[{now - started:5.1f} s] " + " ".join(
                    f"{r}:{states[r].value if r in states else '-'}" for r in ids)
                    + f"  goals done: {' '.join(sorted(done)) or '-'}", flush=True)
            stop.wait(0.25)
    finally:
        group.stop_all(grace_s=5.0)
        if bus is not None:
            bus.close()
    return _finish(opts, ids, seen, world_map, out_dir, stats_path, time.monotonic() - started)


def _wait_present(bus: Any, key: str, group: ProcessGroup, stop: threading.Event,
                  name: str) -> None:
    deadline = time.monotonic() + 30.0
    while not bus.present(key, timeout_s=0.5):
        if time.monotonic() > deadline or not group.children[-1].alive or stop.is_set():
            raise RuntimeError(f"the {name} did not come up; see {group.log_dir}/{name}.log")
        time.sleep(0.2)


def _finish(opts: ExploreOptions, ids: list[str], seen: _Seen, world_map: WorldMap,
            out_dir: Path, stats_path: Path, duration_s: float) -> dict[str, Any]:
    with seen.lock:
        tracks = dict(seen.tracks)
        collisions = len(seen.collisions)
        events = list(seen.goal_events)
        grid = seen.grid
        errors_m = list(seen.pose_errors_m)
    reached = [name for _, name, state, _ in events if state == GoalState.REACHED.value]
    mapper: dict[str, Any] = {}
    if stats_path.exists():
        stats = json.loads(stats_path.read_text())
        mapper = {k: stats[k] for k in ("scans_processed", "scans_skipped", "scans_rejected",
                                        "corrections_published", "grids_published",
                                        "plans_published", "replans_blocked")}
        if stats["scans_processed"]:
            mapper["mapper_ms_per_scan"] = round(
                1000.0 * stats["mapper_time_s"] / stats["scans_processed"], 2)
        mapper["plan_time_max_ms"] = round(1000.0 * stats["plan_time_max_s"], 1)
    if errors_m:
        mapper["leader_pose_error_rms_m"] = round(
            math.sqrt(sum(e * e for e in errors_m) / len(errors_m)), 4)
        mapper["leader_pose_error_max_m"] = round(max(errors_m), 4)
    distance_errors = map_distance_errors(grid, world_map) if grid is not None else {}
    report = build_report(
        tracks, ids, radius_m=ROBOT_RADIUS_M, collisions=collisions, duration_s=duration_s,
        extra={"demo": "explore", "map": world_map.name, "fleet": opts.fleet,
               "delay_s": opts.delay_s, "controller": opts.controller,
               "goals": list(opts.goals), "goals_reached": reached,
               "goal_events": [{"goal": n, "state": s, "reason": r} for _, n, s, r in events],
               "map_distance_errors": distance_errors, "mapper": mapper},
    )
    write_report(report, out_dir)
    try:
        plot_map(grid, tracks, ids, world_map, list(opts.goals), reached, out_dir / "map.png")
    except ImportError:
        log.warning("matplotlib is not installed: no map.png")
    return report
