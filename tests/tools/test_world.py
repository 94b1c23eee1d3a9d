"""Physics core of the world simulator, its map files and its settings (no sockets)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from convoy_runtime.engine.config import load_settings
from convoy_runtime.engine.errors import ConfigError
from convoy_runtime.tools.sim.world import RobotParams, World
from convoy_runtime.tools.sim.world_config import WorldSettings
from convoy_runtime.tools.sim.world_map import Segment, WorldMap, load_map, shipped_maps
from protocols.messages import SimEventKind

pytestmark = pytest.mark.timeout(60)

IDEAL = RobotParams(motor_time_constant_s=0.0, max_wheel_accel_radps2=1e9,
                    max_wheel_speed_radps=100.0)
"""Motors that follow their setpoint at once: kinematics only."""


def _run(world: World, seconds: float, dt_s: float = 0.005) -> list:
    events = []
    for _ in range(round(seconds / dt_s)):
        events += world.step(dt_s)
    return events


def _wall_map(x_m: float) -> WorldMap:
    """A single wall across the x axis at ``x_m``."""
    return WorldMap(name="wall", walls=(Segment(x_m, -5.0, x_m, 5.0),))


# -- kinematics ------------------------------------------------------------------------------


def test_straight_line_from_equal_wheel_speeds() -> None:
    world = World()
    world.add_robot("a", x_m=1.0, y_m=2.0, yaw_rad=math.pi / 4, params=IDEAL)
    world.set_wheel_setpoints("a", 5.0, 5.0)
    _run(world, 2.0)
    distance = 5.0 * IDEAL.wheel_radius_m * 2.0
    pose = world.pose("a")
    assert pose.x_m == pytest.approx(1.0 + distance / math.sqrt(2), abs=1e-9)
    assert pose.y_m == pytest.approx(2.0 + distance / math.sqrt(2), abs=1e-9)
    assert pose.yaw_rad == pytest.approx(math.pi / 4, abs=1e-12)
    assert world.twist("a").v_mps == pytest.approx(5.0 * IDEAL.wheel_radius_m)
    assert world.distance_m("a") == pytest.approx(distance)


def test_circle_from_unequal_wheel_speeds() -> None:
    world = World()
    world.add_robot("a", x_m=0.0, y_m=0.0, params=IDEAL)
    left, right = 4.0, 6.0
    world.set_wheel_setpoints("a", left, right)
    r, b = IDEAL.wheel_radius_m, IDEAL.wheel_base_m
    v = r * (left + right) / 2
    omega = r * (right - left) / b
    radius = v / omega
    _run(world, 3.0)
    pose = world.pose("a")
    # Centre of the circle is at (0, radius): every point is `radius` away from it.
    assert math.hypot(pose.x_m, pose.y_m - radius) == pytest.approx(radius, abs=1e-9)
    assert pose.yaw_rad == pytest.approx(omega * 3.0, abs=1e-9)
    assert world.twist("a").omega_radps == pytest.approx(omega)
    # A full turn brings it back where it started.
    _run(world, 2 * math.pi / omega - 3.0, dt_s=(2 * math.pi / omega - 3.0) / 1000)
    assert world.pose("a").x_m == pytest.approx(0.0, abs=1e-6)
    assert world.pose("a").y_m == pytest.approx(0.0, abs=1e-6)


def test_turn_on_the_spot_does_not_translate() -> None:
    world = World()
    world.add_robot("a", x_m=1.0, y_m=1.0, params=IDEAL)
    world.set_wheel_setpoints("a", -3.0, 3.0)
    _run(world, 1.0)
    pose = world.pose("a")
    assert (pose.x_m, pose.y_m) == pytest.approx((1.0, 1.0), abs=1e-12)
    expected = math.remainder(2 * 3.0 * IDEAL.wheel_radius_m / IDEAL.wheel_base_m, math.tau)
    assert pose.yaw_rad == pytest.approx(expected, abs=1e-9)


# -- motors -----------------------------------------------------------------------------------


def test_motor_lag_is_first_order() -> None:
    tau = 0.1
    params = RobotParams(motor_time_constant_s=tau, max_wheel_accel_radps2=1e9)
    world = World()
    world.add_robot("a", x_m=0.0, y_m=0.0, params=params)
    world.set_wheel_setpoints("a", 10.0, 10.0)
    _run(world, tau, dt_s=0.001)
    left, right = world.wheel_speeds_radps("a")
    assert left == pytest.approx(10.0 * (1 - math.exp(-1)), rel=1e-6)
    assert right == left
    _run(world, 9 * tau, dt_s=0.001)
    assert world.wheel_speeds_radps("a")[0] == pytest.approx(10.0, rel=1e-3)


def test_acceleration_and_speed_limits() -> None:
    params = RobotParams(motor_time_constant_s=0.0, max_wheel_accel_radps2=20.0,
                         max_wheel_speed_radps=8.0)
    world = World()
    world.add_robot("a", x_m=0.0, y_m=0.0, params=params)
    world.set_wheel_setpoints("a", 100.0, -100.0)
    _run(world, 0.2)
    left, right = world.wheel_speeds_radps("a")
    assert left == pytest.approx(4.0)  # 20 rad/s² for 0.2 s
    assert right == pytest.approx(-4.0)
    _run(world, 1.0)
    assert world.wheel_speeds_radps("a") == pytest.approx((8.0, -8.0))


# -- encoders and odometry errors ---------------------------------------------------------------


@pytest.mark.parametrize("tau", [0.0, 0.08])
def test_encoder_counts_match_distance(tau: float) -> None:
    params = RobotParams(motor_time_constant_s=tau, ticks_per_rev=1440)
    world = World()
    world.add_robot("a", x_m=0.0, y_m=0.0, params=params)
    world.set_wheel_setpoints("a", 6.0, 6.0)
    _run(world, 1.5)
    world.set_wheel_setpoints("a", 0.0, 0.0)
    _run(world, 1.0)
    left, right = world.encoder_counts("a")
    assert isinstance(left, int) and isinstance(right, int)
    expected = world.distance_m("a") / (2 * math.pi * params.wheel_radius_m) * 1440
    assert left == right
    # Quantisation: the count is the floor of the exact value.
    assert expected - 1 < left <= expected + 1e-6


def test_encoders_count_backwards() -> None:
    world = World()
    world.add_robot("a", x_m=0.0, y_m=0.0, params=IDEAL)
    world.set_wheel_setpoints("a", -2.0 * math.pi, -2.0 * math.pi)
    _run(world, 1.0)
    assert world.encoder_counts("a") == (-IDEAL.ticks_per_rev, -IDEAL.ticks_per_rev)


def test_wheel_radius_bias_curves_the_robot_while_encoders_agree() -> None:
    params = RobotParams(motor_time_constant_s=0.0, max_wheel_accel_radps2=1e9,
                         radius_error_left=0.02)
    world = World()
    world.add_robot("a", x_m=0.0, y_m=0.0, params=params)
    world.set_wheel_setpoints("a", 5.0, 5.0)
    _run(world, 2.0)
    left, right = world.encoder_counts("a")
    assert left == right
    # The bigger left wheel pushes the robot to the right (clockwise).
    assert world.pose("a").yaw_rad < -0.01


def test_slip_noise_is_seeded() -> None:
    params = RobotParams(motor_time_constant_s=0.0, max_wheel_accel_radps2=1e9, slip_sigma=0.05)

    def final(seed: int) -> tuple[float, float, float]:
        world = World(seed=seed)
        world.add_robot("a", x_m=0.0, y_m=0.0, params=params)
        world.set_wheel_setpoints("a", 5.0, 5.0)
        _run(world, 2.0)
        assert world.encoder_counts("a")[0] == world.encoder_counts("a")[1]
        return world.pose_tuple("a")

    assert final(1) == final(1)
    assert final(1) != final(2)
    # Slip makes the robot wander off the straight line the encoders claim.
    assert abs(final(1)[2]) > 1e-4


# -- collisions -------------------------------------------------------------------------------


def test_robot_wall_collision_is_one_event_and_stops_the_robot() -> None:
    world = World(_wall_map(1.0))
    world.add_robot("a", x_m=0.0, y_m=0.0, params=IDEAL)
    world.set_wheel_setpoints("a", 8.0, 8.0)
    events = _run(world, 5.0)
    assert len(events) == 1
    event = events[0]
    assert event.kind is SimEventKind.COLLISION_WALL
    assert event.robots == ("a",)
    assert (event.x_m, event.y_m) == pytest.approx((1.0, 0.0), abs=1e-6)
    x = world.pose("a").x_m
    assert 1.0 - IDEAL.body_radius_m - 0.002 < x <= 1.0 - IDEAL.body_radius_m
    assert world.twist("a").v_mps == 0.0
    assert world.in_contact("a")
    # Backing off ends the episode; driving in again is a second one.
    world.set_wheel_setpoints("a", -8.0, -8.0)
    assert _run(world, 0.5) == []
    assert not world.in_contact("a")
    world.set_wheel_setpoints("a", 8.0, 8.0)
    assert len(_run(world, 1.0)) == 1
    assert world.collision_count == 2


@pytest.mark.parametrize("dt_s", [0.005, 0.05, 0.5])
def test_no_tunnelling_through_a_wall(dt_s: float) -> None:
    fast = RobotParams(motor_time_constant_s=0.0, max_wheel_accel_radps2=1e9,
                       max_wheel_speed_radps=200.0)
    world = World(_wall_map(1.0))
    world.add_robot("a", x_m=0.0, y_m=0.0, params=fast)
    world.set_wheel_setpoints("a", 150.0, 150.0)  # ~5 m/s: 2.5 m in a 0.5 s step
    events = _run(world, 2.0, dt_s=dt_s)
    assert world.pose("a").x_m <= 1.0 - fast.body_radius_m
    assert len(events) == 1


def test_pushing_on_a_wall_through_uneven_steps_is_one_episode() -> None:
    """A late world tick (big step) then on-time ones: the robot pushing on stays in contact.
    Stopped a sub-step short of the wall, the small steps would carry it out of the contact's
    release distance and into the wall again: a second episode for one push."""
    fast = RobotParams(motor_time_constant_s=0.0, max_wheel_accel_radps2=1e9,
                       max_wheel_speed_radps=200.0)
    world = World(_wall_map(1.0))
    world.add_robot("a", x_m=0.0, y_m=0.0, params=fast)
    world.set_wheel_setpoints("a", 30.0, 30.0)  # ~1 m/s: at the wall after ~0.9 s
    events = []
    for dt_s in [0.01] * 150 + [0.05, 0.002] * 10:
        events += world.step(dt_s)
    assert len(events) == 1, events
    # Stopped at the wall, not short of it.
    assert world.pose("a").x_m == pytest.approx(1.0 - fast.body_radius_m, abs=1e-4)


def test_wall_contact_along_two_segments_is_one_episode() -> None:
    # Two collinear segments meeting right where the robot hits.
    walls = (Segment(1.0, -5.0, 1.0, 0.0), Segment(1.0, 0.0, 1.0, 5.0))
    world = World(WorldMap(walls=walls))
    world.add_robot("a", x_m=0.0, y_m=0.0, params=IDEAL)
    world.set_wheel_setpoints("a", 8.0, 8.0)
    assert len(_run(world, 5.0)) == 1


def test_round_obstacle_stops_the_robot() -> None:
    room = load_map(shipped_maps()["room"])
    world = World(room)
    pillar = room.circles[0]
    world.add_robot("a", x_m=pillar.x_m - 1.0, y_m=pillar.y_m, params=IDEAL)
    world.set_wheel_setpoints("a", 8.0, 8.0)
    events = _run(world, 4.0)
    assert [e.kind for e in events] == [SimEventKind.COLLISION_WALL]
    gap = pillar.x_m - world.pose("a").x_m
    assert gap >= pillar.radius_m + IDEAL.body_radius_m


def test_robot_robot_collision_once_per_episode_and_no_overlap() -> None:
    world = World()
    world.add_robot("a", x_m=0.0, y_m=0.0, params=IDEAL)
    world.add_robot("b", x_m=1.0, y_m=0.0, yaw_rad=math.pi, params=IDEAL)
    world.set_wheel_setpoints("a", 5.0, 5.0)
    world.set_wheel_setpoints("b", 5.0, 5.0)
    events = []
    for _ in range(600):
        events += world.step(0.005)
        ax, ay, _ = world.pose_tuple("a")
        bx, by, _ = world.pose_tuple("b")
        assert math.hypot(ax - bx, ay - by) >= 2 * IDEAL.body_radius_m
    assert len(events) == 1
    assert events[0].kind is SimEventKind.COLLISION_ROBOT
    assert events[0].robots == ("a", "b")
    assert events[0].x_m == pytest.approx(0.5, abs=0.01)


def test_a_standing_robot_is_not_pushed() -> None:
    world = World()
    world.add_robot("a", x_m=0.0, y_m=0.0, params=IDEAL)
    world.add_robot("b", x_m=0.5, y_m=0.0, params=IDEAL)
    world.set_wheel_setpoints("a", 8.0, 8.0)
    events = _run(world, 3.0)
    assert len(events) == 1
    assert world.pose_tuple("b") == (0.5, 0.0, 0.0)
    assert 0.5 - world.pose("a").x_m == pytest.approx(2 * IDEAL.body_radius_m, abs=0.002)


def test_robot_placed_inside_a_wall_is_refused() -> None:
    world = World(_wall_map(1.0))
    with pytest.raises(ConfigError, match=r"'a'.*overlaps a wall"):
        world.add_robot("a", x_m=0.95, y_m=0.0)
    world.add_robot("b", x_m=0.0, y_m=0.0)
    with pytest.raises(ConfigError, match="overlaps robot 'b'"):
        world.add_robot("c", x_m=0.1, y_m=0.0)


# -- map files --------------------------------------------------------------------------------


def test_shipped_maps_load() -> None:
    maps = shipped_maps()
    assert {"lab", "room"} <= set(maps)
    lab = load_map(maps["lab"])
    assert lab.bounds_m() == (0.0, 0.0, 8.0, 6.0)
    room = load_map(maps["room"])
    assert [g.name for g in room.goals] == ["A", "B", "C", "D"]
    assert len(room.measures) == 2
    assert room.measure("L1").true_length_m == pytest.approx(6.0)
    assert room.circles and len(room.walls) > 4
    # Every goal is reachable space: a robot fits there.
    world = World(room)
    for goal in room.goals:
        world.add_robot(f"g{goal.name}", x_m=goal.x_m, y_m=goal.y_m)
    assert room.start_xy_m == (2.4, 0.6) and lab.start_xy_m is None
    office = load_map(maps["office"])
    assert [g.name for g in office.goals] == ["A", "B", "C", "D"]
    assert office.measure("L1").true_length_m == pytest.approx(8.0)
    world = World(office)
    for goal in office.goals:
        world.add_robot(f"g{goal.name}", x_m=goal.x_m, y_m=goal.y_m)
    # The explore demo's convoy fits behind the start: the leader and 4 followers, 0.45 m.
    assert office.start_xy_m is not None
    x_m, y_m = office.start_xy_m
    for i in range(5):
        world.add_robot(f"r{i}", x_m=x_m - 0.45 * i, y_m=y_m)


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "bad.toml"
    path.write_text(text, encoding="utf-8")
    return path


def test_map_missing_key_names_file_and_key(tmp_path: Path) -> None:
    path = _write(tmp_path, "[[wall]]\nx1_m = 0\ny1_m = 0\nx2_m = 1\ny2_m = 0\n"
                            "[[wall]]\ny1_m = 0\nx2_m = 1\ny2_m = 1\n")
    with pytest.raises(ConfigError) as info:
        load_map(path)
    assert str(path) in str(info.value)
    assert "'wall[1].x1_m': missing" in str(info.value)


def test_map_unknown_key_is_an_error(tmp_path: Path) -> None:
    path = _write(tmp_path, "[[circle]]\nx_m = 1\ny_m = 1\nradius = 0.2\n")
    with pytest.raises(ConfigError, match=r"unknown key 'circle\[0\]\.radius'"):
        load_map(path)


def test_map_bad_values_are_errors(tmp_path: Path) -> None:
    cases = {
        "[[measure]]\nname = 'L1'\nx1_m = 0\ny1_m = 0\nx2_m = 3\ny2_m = 0\ntrue_length_m = 4\n":
            r"'measure\[0\]'.*true_length_m",
        "[[box]]\nx_min_m = 1\ny_min_m = 0\nx_max_m = 0\ny_max_m = 1\n": r"'box\[0\]'",
        "[[goal]]\nname = 'A'\nx_m = 1\ny_m = 1\n[[goal]]\nname = 'A'\nx_m = 2\ny_m = 1\n":
            "goal names appear more than once",
        "[[wall]]\nx1_m = 'a'\ny1_m = 0\nx2_m = 1\ny2_m = 0\n": r"'wall\[0\]\.x1_m' = 'a'",
        "[start]\nx_m = 1.0\n": r"'start\.y_m': missing",
        "[start]\nx_m = 1.0\ny_m = 1.0\nyaw_rad = 0.5\n": r"unknown key 'start\.yaw_rad'",
    }
    for text, pattern in cases.items():
        with pytest.raises(ConfigError, match=pattern):
            load_map(_write(tmp_path, text))


def test_map_not_toml_or_missing(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_map(_write(tmp_path, "[[wall]\n"))
    with pytest.raises(ConfigError, match=r"does not exist.*lab"):
        load_map(tmp_path / "nope.toml")


def test_polyline_and_box_become_segments(tmp_path: Path) -> None:
    path = _write(tmp_path, "[[polyline]]\npoints_m = [[0, 0], [2, 0], [2, 1]]\nclosed = true\n"
                            "[[box]]\nx_min_m = 0.5\ny_min_m = 0.2\nx_max_m = 0.7\ny_max_m = 0.4\n")
    world_map = load_map(path)
    assert len(world_map.walls) == 3 + 4
    assert world_map.walls[2] == Segment(2.0, 1.0, 0.0, 0.0)
    assert world_map.name == "bad"


# -- settings ---------------------------------------------------------------------------------


def test_world_settings_from_toml(tmp_path: Path) -> None:
    path = tmp_path / "world.toml"
    path.write_text(
        'fleet = "lab"\nmap_file = "room"\ndt_s = 0.01\n'
        "[dynamics]\nslip_sigma = 0.01\n"
        '[[robots]]\nid = "r1"\nx_m = 2.4\ny_m = 0.6\nlidar = true\n'
        '[[robots]]\nid = "r2"\nx_m = 1.9\ny_m = 0.6\narduino_port = 7102\n'
        "[robots.dynamics]\nradius_error_left = 0.01\n",
        encoding="utf-8",
    )
    settings = load_settings(WorldSettings, path)
    assert [r.id for r in settings.robots] == ["r1", "r2"]
    assert settings.robots[0].lidar and not settings.robots[1].lidar
    assert settings.dynamics_of(settings.robots[0]).slip_sigma == 0.01
    assert settings.dynamics_of(settings.robots[1]).radius_error_left == 0.01
    assert settings.geometry_of(settings.robots[1]) == settings.geometry
    assert settings.map_path() == shipped_maps()["room"]


def test_world_settings_errors_name_the_key(tmp_path: Path) -> None:
    path = tmp_path / "world.toml"
    path.write_text('[[robots]]\nid = "r1"\nspeed = 2\n', encoding="utf-8")
    with pytest.raises(ConfigError, match=r"unknown key 'robots\.0\.speed'.*world\.toml"):
        load_settings(WorldSettings, path)
    path.write_text('[[robots]]\nid = "r1"\n[[robots]]\nid = "r1"\nx_m = 1\n', encoding="utf-8")
    with pytest.raises(ConfigError, match="more than once"):
        load_settings(WorldSettings, path)
    path.write_text('[[robots]]\nid = "r/1"\n', encoding="utf-8")
    with pytest.raises(ConfigError, match=r"robots\.0\.id"):
        load_settings(WorldSettings, path)
