"""``convoy demo --explore`` on the shared launcher: the planned fleet (scanner, planner
source, offboard service), the reference path of its report, and a short run (two goals,
one follower)."""

from __future__ import annotations

import itertools
import math
import threading
import tomllib
from pathlib import Path

import pytest

from convoy_runtime.engine.config import AgentSettings, load_settings
from convoy_runtime.tools.explore import ExploreOptions, map_distance_errors, run_explore
from convoy_runtime.tools.launch import plan_fleet
from convoy_runtime.tools.report import Track, build_report
from convoy_runtime.tools.sim.world_config import WorldSettings
from convoy_runtime.tools.sim.world_map import load_map, shipped_maps
from offboard.ros_map import read_ros_map
from offboard.service import grid_message
from offboard.settings import OffboardSettings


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
"""Bound on the leader's position error (its estimate against the world's ground truth) in a
second run localised in the first run's kept map. The map is in the world's frame to about a
centimetre (the first run's own error is ~1 cm RMS); scan registration against it adds about
as much; 5 cm is a quarter of a goal's tolerance (0.2 m) and half the planner's inflation
margin (0.1 m), so the leader passes where the plan says. Measured: 0.8 cm RMS (1.7 cm max)."""


@pytest.mark.integration
@pytest.mark.slow
@pytest.mark.timeout(200)
def test_a_second_run_in_the_kept_map_finds_the_leader_and_plans_on_it(tmp_path: Path) -> None:
    stop = threading.Event()
    first = run_explore(ExploreOptions(followers=1, goals=("A", "B"), out_dir=tmp_path / "one",
                                       max_duration_s=55.0), stop=stop)
    assert first["goals_reached"] == ["A", "B"], first["goal_events"]
    kept = tmp_path / "one" / "kept-map"
    assert (kept / "manifest.json").exists()
    # The second run is not told where the leader stands: the service searches the kept map.
    second = run_explore(ExploreOptions(followers=1, goals=("A", "B"), out_dir=tmp_path / "two",
                                        max_duration_s=55.0, kept_map=kept,
                                        kept_map_start_known=False), stop=stop)
    assert second["goals_reached"] == ["A", "B"], second["goal_events"]
    assert second["collisions"] == 0
    mapper = second["mapper"]
    loc = mapper["localisation"]
    assert loc["hypotheses"] > 50 and loc["score"] >= 0.6, loc
    assert math.hypot(loc["pose"][0] - 2.4, loc["pose"][1] - 0.6) < 0.05, loc
    assert mapper["leader_pose_error_rms_m"] <= KEPT_MAP_POSE_ERROR_RMS_M, mapper
    # Without exploring: the first grid of the second run (what its planner started on) is
    # the whole room the first run had mapped by its end, where the first run started on
    # what one scan shows. The leader's way is no longer than the first run's (the room's
    # walls and obstacles are in view from the start, so the first run explores little and
    # it is not shorter either: see docs/mapping.md).
    run1, run2 = first["run"], second["run"]
    assert run2["first_map_known_m2"] >= 0.95 * run1["last_map_known_m2"], (run1, run2)
    assert run1["first_map_known_m2"] < 0.9 * run1["last_map_known_m2"], run1
    assert run2["leader_distance_m"] <= run1["leader_distance_m"] * 1.05, (run1, run2)
    assert run2["kept_map"] == str(kept)
