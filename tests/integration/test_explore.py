"""``convoy demo --explore`` on the shared launcher: the planned fleet (scanner, planner
source, offboard service), the world's start, the reference path of its report, a short run
(two goals, one follower), why the office's first plan to A is wrong, and a second run in the
office's kept map that drives the short way."""

from __future__ import annotations

import itertools
import math
import threading
import tomllib
from pathlib import Path

import numpy as np
import pytest

from convoy_runtime.engine.config import AgentSettings, load_settings
from convoy_runtime.engine.errors import ConfigError
from convoy_runtime.tools.explore import ExploreOptions, map_distance_errors, run_explore
from convoy_runtime.tools.launch import plan_fleet
from convoy_runtime.tools.report import Track, build_report
from convoy_runtime.tools.sim.world_config import WorldSettings
from convoy_runtime.tools.sim.world_map import load_map, shipped_maps
from offboard.grid import GridExport, GridMap
from offboard.planner import Planner, PlannerConfig
from offboard.ros_map import read_ros_map
from offboard.service import grid_message
from offboard.settings import OffboardSettings, PlannerSettings


def test_plan_has_the_scanner_the_planner_and_the_offboard_service(tmp_path: Path) -> None:
    plan = plan_fleet(ExploreOptions(followers=2).fleet_options(), tmp_path)
    leader = load_settings(AgentSettings, plan.config_files["r0"])
    follower = load_settings(AgentSettings, plan.config_files["r2"])
    world = load_settings(WorldSettings, plan.config_files["world"])
    offboard = load_settings(OffboardSettings, plan.config_files["offboard"])
    assert leader.leader.source == "planner" and follower.leader.source == "course"
    assert plan.lidar_port is not None
    assert leader.lidar.port == f"socket://127.0.0.1:{plan.lidar_port}"
    assert follower.lidar.port == ""
    raw = tomllib.loads(plan.config_files["world"].read_text())
    assert raw["robots"][0]["lidar"] is True and raw["robots"][0]["lidar_port"] == plan.lidar_port
    assert not any(r.get("lidar") for r in raw["robots"][1:])
    assert world.map_file == "room"
    assert [(r.x_m, r.y_m) for r in world.robots] == [(2.4, 0.6), (1.95, 0.6), (1.5, 0.6)]
    assert offboard.leader == "r0" and offboard.zenoh.connect == [plan.router_endpoint]
    assert plan.offboard_stats_file == tmp_path / "offboard-stats.json"


def test_the_world_gives_the_start_and_a_world_without_one_is_named(tmp_path: Path) -> None:
    plan = plan_fleet(ExploreOptions(followers=2, map_name="office").fleet_options(), tmp_path)
    world = load_settings(WorldSettings, plan.config_files["world"])
    assert world.map_file == "office"
    assert [(r.x_m, r.y_m) for r in world.robots] == [(4.0, 0.6), (3.55, 0.6), (3.1, 0.6)]
    assert ExploreOptions(map_name="office", start_xy_m=(5.0, 1.0)).start() == (5.0, 1.0)
    with pytest.raises(ConfigError, match=r"lab\.toml has no start table"):
        ExploreOptions(map_name="lab").fleet_options()
    no_goals = tmp_path / "hall.toml"
    no_goals.write_text("[start]\nx_m = 1.0\ny_m = 1.0\n[[goal]]\nname = 'A'\nx_m = 2.0\n"
                        "y_m = 1.0\n")
    out = tmp_path / "run"
    with pytest.raises(ConfigError, match=r"hall\.toml has no goal B, C, D \(its goals: A\)"):
        run_explore(ExploreOptions(map_name=str(no_goals), out_dir=out),
                    stop=threading.Event())
    assert not out.exists()


def test_the_demo_names_a_wrong_world_before_starting_anything(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from convoy_runtime.cli.main import app

    runner = CliRunner()
    alone = runner.invoke(app, ["demo", "--world", "office"])
    assert alone.exit_code == 2 and "--world is the world of --explore" in alone.output
    out = tmp_path / "run"
    missing = runner.invoke(app, ["demo", "--explore", "--headless", "--out", str(out),
                                  "--world", "nowhere"])
    assert missing.exit_code == 3, missing.output
    assert "map file nowhere does not exist (shipped maps: lab, office, room)" in missing.output
    assert not out.exists()
    lab = runner.invoke(app, ["demo", "--explore", "--headless", "--out", str(out),
                              "--world", "lab"])
    assert lab.exit_code == 3 and "lab.toml has no start table" in lab.output, lab.output
    assert not out.exists()


def _scanned_grid(world: str, poses: list[tuple[float, float, float]]) -> GridExport:
    """The grid the URG-04LX's scans (no noise) from ``poses`` of ``world`` make, as the
    offboard mapper would with exact poses."""
    from convoy_runtime.tools.sim.raycast import cast_rays
    from protocols.scip import DEFAULT_PARAMETERS as urg

    world_map = load_map(shipped_maps()[world])
    segments = [w.as_tuple() for w in world_map.walls]
    circles = [c.as_tuple() for c in world_map.circles]
    beams = [urg.step_angle_rad(step) for step in range(urg.first_step, urg.last_step + 1)]
    grid = GridMap(resolution_m=0.05, initial_size_m=10.0, center_xy_m=poses[0][:2])
    for x, y, yaw in poses:
        sensor = (x + 0.05 * math.cos(yaw), y + 0.05 * math.sin(yaw), yaw)
        ranges = cast_rays(*sensor, beams, segments, circles, urg.max_range_mm / 1000.0)
        grid.integrate_ranges(sensor, ranges, beams, max_range_m=urg.max_range_mm / 1000.0)
    return grid.export()


def test_in_the_office_the_first_plan_to_a_goes_through_the_partition_the_cabinet_hides(
) -> None:
    # What makes a run in a kept map shorter there: from the start, one scan leaves the stretch
    # of the partition behind the cabinet unknown (hence free to the planner), so the first
    # plan to A crosses y = 3.5 left of the door; on the whole room the way is by the door.
    office = load_map(shipped_maps()["office"])
    assert office.start_xy_m is not None
    start, goal = office.start_xy_m, office.goal("A")
    planner = Planner(PlannerConfig(robot_radius_m=PlannerSettings().robot_radius_m,
                                    inflation_margin_m=PlannerSettings().inflation_margin_m))

    def crossing_x(path: np.ndarray) -> float:
        i = int(np.argmax(path[:, 1] >= 3.5))
        return float(path[i, 0])

    first = planner.plan(_scanned_grid("office", [(*start, 0.0)]), start, (goal.x_m, goal.y_m))
    room = [(x + 0.5, y, yaw) for x in range(8) for y in (0.5, 1.5, 2.0, 3.0, 4.2, 5.3)
            for yaw in (0.0, math.pi)]
    whole = planner.plan(_scanned_grid("office", room), start, (goal.x_m, goal.y_m))
    assert first.ok and whole.ok, (first.reason, whole.reason)
    assert crossing_x(first.path_xy_m) < 6.8 <= crossing_x(whole.path_xy_m)
    assert first.length_m < 0.7 * whole.length_m, (first.length_m, whole.length_m)


def _line(points: list[tuple[float, float]], step_m: float = 0.005) -> list[tuple[float, float]]:
    out = []
    for (x1, y1), (x2, y2) in itertools.pairwise(points):
        n = max(1, int(math.hypot(x2 - x1, y2 - y1) / step_m))
        out += [(x1 + (x2 - x1) * k / n, y1 + (y2 - y1) * k / n) for k in range(n)]
    return out


def test_follower_on_the_pre_history_is_on_the_path_when_the_leader_comes_back() -> None:
    # The explore leader's way from C to D passes ~1.2 m from where the last followers start.
    leader, follower = Track("r0"), Track("r1")
    for i, (x, y) in enumerate(_line([(2.4, 0.6), (5.0, 0.6), (5.0, 3.8), (1.2, 3.8),
                                      (1.2, 1.8)])):
        leader.add(0.02 * i, x, y, 0.0, 0.2)
    for i in range(200):
        follower.add(0.02 * i, 1.05 + 0.005 * i, 0.6, 0.0, 0.2)
    report = build_report({"r0": leader, "r1": follower}, ["r0", "r1"])
    assert report["robots"][1]["cross_track_max_m"] < 0.01


@pytest.mark.integration
@pytest.mark.timeout(90)
def test_two_goals_with_one_follower(tmp_path: Path) -> None:
    stop = threading.Event()
    report = run_explore(ExploreOptions(followers=1, goals=("A", "B"), out_dir=tmp_path,
                                        max_duration_s=55.0), stop=stop)
    assert report["goals_reached"] == ["A", "B"], report["goal_events"]
    assert report["collisions"] == 0
    follower = report["robots"][1]
    assert follower["min_gap_m"] >= 0.15
    assert follower["cross_track_max_m"] <= 0.2
    # It kept up: the run ends when the leader reaches B, a delay T and a spacing behind.
    assert follower["distance_m"] > 0.5 * report["robots"][0]["distance_m"] > 1.5
    assert report["mapper"]["scans_processed"] > 0
    assert report["map_distance_errors"]["L1"]["measured_m"] is not None
    assert (tmp_path / "report.json").exists() and (tmp_path / "map.png").exists()
    # The same grid for ROS map_server: it measures the room's wall as the report did.
    ros = read_ros_map(tmp_path / "map.yaml")
    assert (tmp_path / "map.pgm").exists() and (ros.data == 100).sum() > 100
    from_ros = map_distance_errors(grid_message(ros), load_map(shipped_maps()["room"]))
    assert from_ros["L1"]["measured_m"] == pytest.approx(
        report["map_distance_errors"]["L1"]["measured_m"], abs=0.1)


KEPT_MAP_POSE_ERROR_RMS_M = 0.05
"""Bound on the leader's position error (its estimate against the world's ground truth at the
estimate's time stamp) in a second run localised in the first run's kept map. The map is in
the world's frame to about a centimetre; scan registration against it adds about as much;
5 cm is a quarter of a goal's tolerance (0.2 m) and half the planner's inflation margin
(0.1 m), so the leader passes where the plan says. Measured in the office: see
docs/mapping.md."""


@pytest.mark.integration
@pytest.mark.slow
@pytest.mark.timeout(330)
def test_a_second_run_in_the_kept_map_finds_the_leader_and_drives_the_short_way(
        tmp_path: Path) -> None:
    # The office: goal A is behind a partition that the cabinet hides from the start, so the
    # first run drives to the cabinet, finds the wall and turns back to the door; the second
    # run, in the map the first kept, drives to the door at once.
    stop = threading.Event()
    first = run_explore(ExploreOptions(followers=1, goals=("A",), map_name="office",
                                       out_dir=tmp_path / "one", max_duration_s=150.0),
                        stop=stop)
    assert first["goals_reached"] == ["A"], first["goal_events"]
    kept = tmp_path / "one" / "kept-map"
    assert (kept / "manifest.json").exists()
    # The second run is not told where the leader stands: the service searches the kept map.
    second = run_explore(ExploreOptions(followers=1, goals=("A",), map_name="office",
                                        out_dir=tmp_path / "two", max_duration_s=120.0,
                                        kept_map=kept, kept_map_start_known=False), stop=stop)
    assert second["goals_reached"] == ["A"], second["goal_events"]
    assert first["collisions"] == 0 and second["collisions"] == 0
    mapper = second["mapper"]
    loc = mapper["localisation"]
    assert loc["hypotheses"] > 50 and loc["score"] >= 0.6, loc
    assert math.hypot(loc["pose"][0] - 4.0, loc["pose"][1] - 0.6) < 0.05, loc
    assert mapper["leader_pose_error_rms_m"] <= KEPT_MAP_POSE_ERROR_RMS_M, mapper
    run1, run2 = first["run"], second["run"]
    # Without exploring: the second run's first grid (what its planner started on) is the
    # map the first run had at its end, where the first run started on what one scan shows,
    # and had to replan for the wall it found behind the cabinet.
    assert run2["first_map_known_m2"] >= 0.95 * run1["last_map_known_m2"], (run1, run2)
    assert run1["first_map_known_m2"] < 0.5 * run1["last_map_known_m2"], run1
    assert run1["replans_blocked"] >= 1 and run2["replans_blocked"] == 0, (run1, run2)
    # The short way: distance driven is the robust measure (measured 16.9 m against 10.3 m);
    # the time follows it (measured 90 s against 53 s).
    assert run2["leader_distance_m"] <= 0.75 * run1["leader_distance_m"], (run1, run2)
    assert run2["goals_s"] < run1["goals_s"], (run1, run2)
    assert run2["kept_map"] == str(kept)
