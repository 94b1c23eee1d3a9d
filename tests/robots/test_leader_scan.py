"""The leader's scanner streaming (virtual URG over socket://), correction smoothing, obstacle
stop and path tracking."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from dataclasses import dataclass

import pytest

from convoy_runtime.engine.bus import MemoryBus, MemoryNetwork, Received
from convoy_runtime.engine.config import AgentSettings
from convoy_runtime.engine.control.pursuit import PathTracker
from convoy_runtime.tools.sim.virtual_urg import VirtualUrg, VirtualUrgServer, square_room_ranges
from protocols.keys import robot_key
from protocols.messages import LaserScan, Pose2D, VelocityCommand
from robots import leader as leader_module
from robots.leader import CorrectionBlender, LeaderRole, obstacle_ahead
from tests.conftest import wait_until

pytestmark = pytest.mark.timeout(60)


@dataclass(frozen=True)
class _Odometry:
    stamp_ns: int
    x_m: float = 0.5
    y_m: float = -0.25
    yaw_rad: float = 0.3
    v_mps: float = 0.0
    omega_radps: float = 0.0


class _Link:
    """Just what the leader reads of the Arduino driver: a fresh odometry snapshot."""

    @property
    def odometry(self) -> _Odometry:
        return _Odometry(stamp_ns=time.monotonic_ns())


def _settings(**leader: object) -> AgentSettings:
    data: dict[str, object] = {"fleet": "t", "robot_id": "r0", "role": "leader",
                               "leader": {"source": "bus", **leader}}
    return AgentSettings.model_validate(data)


@pytest.fixture
def urg_server() -> Iterator[VirtualUrgServer]:
    with VirtualUrgServer(VirtualUrg(range_fn=square_room_ranges(half_size_m=2.0),
                                     noise_sigma_m=0.0)) as srv:
        yield srv


@pytest.mark.integration
def test_scans_stream_to_the_bus_with_the_odometry_pose(urg_server: VirtualUrgServer) -> None:
    net = MemoryNetwork()
    s = _settings().model_copy(update={"lidar": AgentSettings().lidar.model_copy(
        update={"port": urg_server.url})})
    s = s.model_copy(update={"initial_pose": s.initial_pose.model_copy(update={"x_m": 1.0})})
    got: list[LaserScan] = []
    listener = MemoryBus("listener", net)
    arrivals_ns: list[int] = []

    def on_scan(rec: Received[LaserScan]) -> None:
        arrivals_ns.append(time.monotonic_ns())
        got.append(rec.msg)

    listener.subscribe(robot_key("t", "r0", "scan"), LaserScan, on_scan)
    leader = LeaderRole(s, MemoryBus("r0", net), link=_Link())
    assert leader.scan_age_s(time.monotonic_ns()) == math.inf
    leader.open()
    try:
        assert wait_until(lambda: len(got) >= 3, timeout_s=5.0)
        scan = got[-1]
        assert len(scan.ranges_m) == 682
        front = scan.ranges_m[384 - 44]
        assert front == pytest.approx(2.0, abs=0.002)
        # initial pose (1, 0, 0) ∘ odometry (0.5, -0.25, 0.3); standing still, no extrapolation
        assert scan.odom_pose.x_m == pytest.approx(1.5, abs=1e-4)
        assert scan.odom_pose.y_m == pytest.approx(-0.25, abs=1e-4)
        assert scan.odom_pose.yaw_rad == pytest.approx(0.3, abs=1e-4)
        assert [m.seq for m in got] == sorted(m.seq for m in got)
        # As a subscriber got the newest scan, the leader's own copy was fresh.
        age = leader.scan_age_s(arrivals_ns[-1])
        assert age is not None and age < 0.1
    finally:
        leader.close()
    count = len(got)
    time.sleep(0.3)
    assert len(got) == count  # closed: no more scans
    assert leader.scan_age_s(time.monotonic_ns()) > 0.25  # type: ignore[operator]


def test_no_scanner_means_no_scan_age() -> None:
    leader = LeaderRole(_settings(), MemoryBus("r0"))
    leader.open()
    assert leader.scan_age_s(time.monotonic_ns()) is None
    leader.close()


def test_correction_is_blended_in_without_a_jump() -> None:
    blender = CorrectionBlender(blend_s=1.0)
    assert blender.value(0.0) == Pose2D()
    blender.update(Pose2D(x_m=1.0, yaw_rad=0.4), 10.0)
    assert blender.value(10.0).x_m == pytest.approx(0.0)
    assert blender.value(10.5).x_m == pytest.approx(0.5)
    assert blender.value(10.5).yaw_rad == pytest.approx(0.2)
    assert blender.value(11.0).x_m == pytest.approx(1.0)
    # A stream of corrections alternating by 1 m (a mapper glitch) at 10 Hz, sampled at 20 Hz:
    # the applied value never moves more than blend rate × tick.
    last = blender.value(11.0).x_m
    t = 11.0
    for k in range(40):
        if k % 2 == 0:
            blender.update(Pose2D(x_m=0.0 if (k // 2) % 2 else 2.0), t)
        t += 0.05
        now = blender.value(t).x_m
        assert abs(now - last) <= 2.0 * 0.05 + 1e-9
        last = now
    # Corrections stop arriving (dropped): the last one stays in force, no jump, no reset.
    held = blender.value(t + 1.0)
    assert blender.value(t + 30.0) == held


def test_blend_takes_the_short_way_round() -> None:
    blender = CorrectionBlender(blend_s=1.0)
    blender.update(Pose2D(yaw_rad=3.1), 0.0)
    blender.update(Pose2D(yaw_rad=-3.1), 1.0)
    mid = blender.value(1.5).yaw_rad
    assert abs(abs(mid) - math.pi) < 0.01


def _ranges_with_wall_ahead(distance_m: float, n: int = 682) -> tuple[list[float], float, float]:
    a_min, inc = -2.0944, 4.1888 / (n - 1)
    ranges = []
    for i in range(n):
        c = math.cos(a_min + i * inc)
        ranges.append(distance_m / c if c > 0.05 and distance_m / c < 5.6 else 0.0)
    return ranges, a_min, inc


def test_obstacle_ahead_sees_only_the_corridor() -> None:
    ranges, a_min, inc = _ranges_with_wall_ahead(0.30)
    beams = [(math.cos(a_min + i * inc), math.sin(a_min + i * inc)) for i in range(len(ranges))]
    hit = obstacle_ahead(ranges, beams, mount_x_m=0.05, half_width_m=0.13, reach_m=0.5)
    assert hit == pytest.approx(0.35, abs=1e-6)
    assert obstacle_ahead(ranges, beams, mount_x_m=0.05, half_width_m=0.13, reach_m=0.3) is None
    side = [0.0] * len(ranges)
    side[len(ranges) // 2 + 150] = 0.3  # a return well to the left: outside the corridor
    assert obstacle_ahead(side, beams, mount_x_m=0.05, half_width_m=0.13, reach_m=0.5) is None


@dataclass(frozen=True)
class _Scan:
    ranges_m: tuple[float, ...]
    angle_min_rad: float
    angle_increment_rad: float
    range_min_m: float = 0.02


def test_leader_stops_at_an_obstacle_inside_its_stopping_distance() -> None:
    net = MemoryNetwork()
    s = _settings()
    leader = LeaderRole(s, MemoryBus("r0", net))
    op = MemoryBus("op", net)
    now = time.monotonic_ns()
    op.publish(robot_key("t", "r0", "cmd"), VelocityCommand(v_mps=0.2, omega_radps=0.0))
    # v = 0.2: stopping distance 0.2² / (2 · 0.5) + 0.1 = 0.14 m beyond the body (0.1 m).
    far, a_min, inc = _ranges_with_wall_ahead(1.0)
    leader._latest_scan = _Scan(tuple(far), a_min, inc)
    assert leader.command(Pose2D(), now_mono_ns=now)[0] == pytest.approx(0.2)
    near, a_min, inc = _ranges_with_wall_ahead(0.15)  # 0.20 m ahead of the axle
    leader._latest_scan = _Scan(tuple(near), a_min, inc)
    assert leader.command(Pose2D(), now_mono_ns=now)[0] == 0.0
    assert leader.obstacle_stops == 1 and leader.obstacle_blocked


def test_a_leader_blocked_before_it_moved_counts_and_says_so() -> None:
    net = MemoryNetwork()
    leader = LeaderRole(_settings(), MemoryBus("r0", net))
    op = MemoryBus("op", net)
    now = time.monotonic_ns()
    near, a_min, inc = _ranges_with_wall_ahead(0.15)
    leader._latest_scan = _Scan(tuple(near), a_min, inc)
    op.publish(robot_key("t", "r0", "cmd"), VelocityCommand(v_mps=0.2, omega_radps=0.0))
    for _ in range(5):  # blocked from the first tick on: one stop, not five, and not none
        assert leader.command(Pose2D(), now_mono_ns=now)[0] == 0.0
    assert leader.obstacle_stops == 1 and leader.obstacle_blocked
    far, a_min, inc = _ranges_with_wall_ahead(1.0)
    leader._latest_scan = _Scan(tuple(far), a_min, inc)
    assert leader.command(Pose2D(), now_mono_ns=now)[0] == pytest.approx(0.2)
    assert not leader.obstacle_blocked


def test_the_obstacle_check_searches_each_scan_once_and_decides_as_obstacle_ahead(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    s = _settings()
    leader = LeaderRole(s, MemoryBus("r0", MemoryNetwork()))
    searches: list[float] = []

    def counted(*args: object, **kwargs: float) -> float | None:
        searches.append(kwargs["reach_m"])
        return obstacle_ahead(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(leader_module, "obstacle_ahead", counted)
    half_width = s.geometry.radius_m + s.leader.corridor_margin_m
    decisions = set()
    for wall_m in (0.05, 0.12, 0.15, 0.2, 0.24, 0.3, 0.5, 1.0, 3.0):
        ranges, a_min, inc = _ranges_with_wall_ahead(wall_m)
        scan = _Scan(tuple(ranges), a_min, inc)
        leader._latest_scan = scan
        beams = [(math.cos(a_min + i * inc), math.sin(a_min + i * inc))
                 for i in range(len(ranges))]
        for v in (0.05, 0.1, 0.2, 0.3, 0.5, 0.8):
            reach = s.geometry.radius_m + v * v / (2.0 * s.safety.decel_mps2) + \
                s.leader.obstacle_margin_m
            expected = obstacle_ahead(ranges, beams, mount_x_m=s.lidar.mount_x_m,
                                      half_width_m=half_width, reach_m=reach) is not None
            assert leader._obstacle_limit(v) == expected, (wall_m, v)
            decisions.add(expected)
    # One search per scan, whatever the number of ticks and speeds that read it.
    assert len(searches) == 9
    assert decisions == {True, False}


@pytest.mark.parametrize("ranges", [
    (), (1.0, 2.5, 0.02), (1.0, math.inf, 2.0), (-math.inf, 1.0), (math.nan, 3.0),
    (1e308, 1e308, 0.5), (math.inf,) * 682, tuple(0.02 + i * 0.008 for i in range(682)),
])
def test_streamed_ranges_carry_zero_for_every_non_finite_range(ranges: tuple[float, ...]) -> None:
    out = leader_module._finite_or_zero(ranges)
    assert type(out) is tuple
    assert out == tuple(r if math.isfinite(r) else 0.0 for r in ranges)


def test_path_tracker_drives_a_unicycle_to_the_end_of_the_path() -> None:
    tracker = PathTracker(lookahead_m=0.35, cruise_mps=0.2, max_omega_radps=2.0, decel_mps2=0.5)
    tracker.set_path([(0.0, 0.0), (2.0, 0.0), (2.0, 1.5)])
    x, y, yaw = 0.0, 0.3, math.pi / 2  # off the path, facing away from it
    max_err = 0.0
    for _ in range(2000):
        v, w = tracker.command(x, y, yaw)
        assert v <= 0.2 + 1e-9 and abs(w) <= 2.0 + 1e-9
        x += v * math.cos(yaw) * 0.05
        y += v * math.sin(yaw) * 0.05
        yaw += w * 0.05
        if 1.0 < x < 1.6 and y < 1.0:
            max_err = max(max_err, abs(y))
    assert math.hypot(x - 2.0, y - 1.5) < 0.06
    assert max_err < 0.05
    assert tracker.command(x, y, yaw) == (0.0, 0.0)
    tracker.set_path([])
    assert tracker.command(0.0, 0.0, 0.0) == (0.0, 0.0)


def test_plan_source_slows_then_stops_when_the_plan_ages() -> None:
    net = MemoryNetwork()
    s = _settings(source="planner")
    leader = LeaderRole(s, MemoryBus("r0", net))
    from protocols.keys import fleet_key
    from protocols.messages import Path

    received: list[Received[Path]] = []
    planner = MemoryBus("offboard", net)
    planner.subscribe(fleet_key("t", "plan"), Path, received.append)
    planner.publish(fleet_key("t", "plan"), Path(poses=tuple(
        Pose2D(x_m=0.1 * k) for k in range(30))))
    # Ages count from the plan's arrival: take that as t0, whenever this thread got to run.
    now_ns = time.monotonic_ns()
    age_s = leader.command_age_s(now_ns)
    assert age_s is not None
    t0 = now_ns - int(age_s * 1e9)
    v_fresh = 0.0
    for k in range(10):  # ramp up at the acceleration limit
        v_fresh, _ = leader.command(Pose2D(), now_mono_ns=t0 + k * 50_000_000)
    assert v_fresh == pytest.approx(0.2, abs=1e-6)
    late = t0 + int(1.2e9)
    v_late, _ = leader.command(Pose2D(), now_mono_ns=late)
    assert 0.0 < v_late < v_fresh
    v_gone, w_gone = leader.command(Pose2D(), now_mono_ns=t0 + int(1.6e9))
    assert (v_gone, w_gone) == (0.0, 0.0)


def test_a_pause_between_driving_ticks_does_not_advance_the_course() -> None:
    s = AgentSettings.model_validate({"fleet": "t", "robot_id": "r0", "role": "leader",
                                      "leader": {"source": "course", "course": "lab",
                                                 "start_delay_s": 0.0}})
    leader = LeaderRole(s, MemoryBus("r0"))
    course = leader.course
    assert course is not None and leader.waiting_to_start
    pose = Pose2D(x_m=0.0, y_m=0.0)
    start_s = 1000.0
    leader.start_course(start_s)

    def at(t_s: float) -> tuple[float, float]:
        return leader.command(pose, now_mono_ns=round((start_s + t_s) * 1e9))

    # Driving ticks at 20 Hz follow the course's own clock: straight, then the turn at 7 s.
    for k in range(1, 140):
        assert at(0.05 * k) == course.command_at(0.05 * k), k
    assert at(7.5) == (0.15, 0.5)
    # The loop stood for 3 s (a stall, or a HOLD and a resume): the turn goes on where it
    # stopped instead of being skipped (at 10.5 s the course is on the next straight).
    v, w = at(10.5)
    assert (v, w) == (0.15, 0.5)
    for k in range(1, 20):
        at(10.5 + 0.05 * k)
    assert at(11.5) == (0.15, 0.5)  # 8.15 s of course time: still in the turn
    assert course.command_at(11.5) == (0.2, 0.0)


def test_the_course_clock_through_its_start_delay_at_a_low_rate_and_behind_an_obstacle() -> None:
    s = AgentSettings.model_validate({"fleet": "t", "robot_id": "r0", "role": "leader",
                                      "leader": {"source": "course", "course": "lab",
                                                 "start_delay_s": 1.0},
                                      "publish": {"pose_rate_hz": 5.0}})
    leader = LeaderRole(s, MemoryBus("r0"))
    course = leader.course
    assert course is not None
    pose = Pose2D(x_m=0.0, y_m=0.0)
    assert leader.course_time_s is None  # not started: nothing for the status to report
    leader.start_course(0.0)  # the course itself starts at 1.0

    def at(t_s: float) -> tuple[float, float]:
        return leader.command(pose, now_mono_ns=round(t_s * 1e9))

    assert at(0.3) == (0.0, 0.0) and at(0.9) == (0.0, 0.0)  # the start delay: standing
    assert leader.course_time_s == pytest.approx(-0.1)
    # 5 Hz ticks follow the course's clock exactly, from its start on: no lag, no slowing.
    for k in range(1, 40):
        t_s = 1.0 + 0.2 * k
        assert at(t_s) == course.command_at(0.2 * k), k
    assert at(9.2) == (0.15, 0.5)  # course time 8.2 s: in the first turn
    # An obstacle stopped the leader on each of these ticks (as its scan would; the flag is
    # the previous tick's): the course waits for it.
    for k in range(1, 31):
        leader.obstacle_blocked = True
        assert at(9.2 + 0.2 * k) == (0.15, 0.5)  # course time stays at 8.2 s
    assert at(15.4) == (0.15, 0.5)  # clear again: 8.4 s, still in the turn
    assert leader.course_time_s == pytest.approx(8.4)  # what the status reports
    assert course.command_at(14.4) == (0.0, 0.0)  # where the wall clock would be: a stop


def test_a_settled_correction_is_handed_out_without_building_it_again() -> None:
    """Every tick of every robot asks for the correction; a follower never gets one, and a
    leader's stands still between blends: the same message is handed out again."""
    blender = CorrectionBlender(blend_s=1.0)
    first = blender.value(0.0)
    assert blender.value(5.0) is first and first == Pose2D()
    blender.update(Pose2D(x_m=1.0), 10.0)
    moving = blender.value(10.5)
    assert moving.x_m == pytest.approx(0.5) and blender.value(10.6) is not moving
    done = blender.value(11.0)
    assert done.x_m == pytest.approx(1.0) and blender.value(12.0) is done
