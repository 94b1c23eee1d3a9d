"""The collision guard against every robot body (issue 14, finding 5).

Unit tests of :meth:`SafetyGuard.max_speed_for_bodies` (what counts, what never does), the
agent's :class:`robots.bodies.FleetBodies` feeding it, and the shipped lockstep scenarios that
force it (``hairpin``, ``parked``, ``crossing``) with every law: the smallest gap between any
two bodies stays at or above 0.15 m, and falls below it with the guard against bodies off.
"""

from __future__ import annotations

import math
import time

import pytest

from convoy_runtime.engine.bus import MemoryBus, MemoryNetwork
from convoy_runtime.engine.config import AgentSettings
from convoy_runtime.engine.control import CONTROLLER_NAMES, Body, GuardLimits, SafetyGuard
from convoy_runtime.tools.sim.lockstep import run_lockstep
from convoy_runtime.tools.sim.metrics import body_gaps_m
from convoy_runtime.tools.sim.scenario import load_scenario
from protocols.keys import robot_key
from protocols.messages import Pose2D, PoseEstimate, Twist2D
from robots.bodies import FleetBodies
from robots.follower import FollowerRole
from tests.conftest import wait_until

pytestmark = pytest.mark.timeout(120)

# Lab scale: 0.15 m between bodies of radius 0.1 m.
D_M = 0.35
LIM = GuardLimits(safety_distance_m=D_M, stop_margin_m=0.03, v_max_mps=0.3, a_max_mps2=0.5)


def _v(x: float, y: float, yaw: float, v: float, w: float, *bodies: Body) -> float:
    return SafetyGuard(LIM).max_speed_for_bodies(x, y, yaw, v, w, bodies)


# -- the rule ------------------------------------------------------------------------------------


def test_a_body_on_the_arc_stops_the_robot_at_the_safety_distance_plus_margin() -> None:
    g = SafetyGuard(LIM)
    # Head on, straight: the same ramp as the gap to the robot ahead.
    for d in (0.6, 0.45, 0.4):
        assert _v(0, 0, 0, 0.3, 0, Body(d, 0.0)) == pytest.approx(g.max_speed_for_gap(d))
    assert _v(0, 0, 0, 0.3, 0, Body(0.38, 0.0)) == 0.0
    # Far beyond the horizon, or behind: no limit.
    assert _v(0, 0, 0, 0.3, 0, Body(5.0, 0.0)) == math.inf
    assert _v(0, 0, 0, 0.3, 0, Body(-0.4, 0.0)) == math.inf


def test_the_predicted_arc_decides_not_the_straight_line() -> None:
    # A body 0.35 m ahead and 0.3 m to the left: straight on the robot passes it at 0.3 m < D,
    # turning right (ω < 0) it does not come near it, turning left into it it stops sooner.
    body = Body(0.35, 0.3)
    straight = _v(0, 0, 0, 0.2, 0.0, body)
    assert straight < 0.2
    assert _v(0, 0, 0, 0.2, -1.0, body) == math.inf
    assert _v(0, 0, 0, 0.2, 0.6, body) < straight


def test_passing_beside_a_body_outside_the_margin_is_never_limited() -> None:
    # Lateral 0.37 m: inside D + m (0.38) but outside D + m/2 (0.365): passes at full speed,
    # whether the robot starts outside D + m or already inside it.
    assert _v(0, 0, 0, 0.3, 0, Body(0.6, 0.37)) == math.inf
    assert _v(0, 0, 0, 0.3, 0, Body(0.05, 0.37)) == math.inf
    # Lateral 0.36 m (< D + m/2): it must stop.
    assert _v(0, 0, 0, 0.3, 0, Body(0.2, 0.36)) < 0.3


def test_a_robot_too_close_may_always_move_apart_and_turn_in_place() -> None:
    # 0.3 m centre to centre (< D): driving away, sideways, or turning away is free...
    for yaw in (math.pi, math.pi / 2, -math.pi / 2):
        assert _v(0, 0, yaw, 0.3, 0.0, Body(0.3, 0.0)) == math.inf
    assert _v(0, 0, math.pi, 0.3, 1.0, Body(0.3, 0.0)) >= 0.3  # its arc curves back later
    # ...driving closer is not.
    assert _v(0, 0, 0, 0.3, 0, Body(0.3, 0.0)) == 0.0
    # Held to a stand by a body, the guard still passes the law's turn in place.
    g = SafetyGuard(LIM)
    out = g.apply(0.2, 1.0, t_s=0.0, gap_m=None, pose=(0.0, 0.0, 0.0), bodies=[Body(0.3, 0.0)])
    assert out.v_mps == 0.0 and out.omega_radps == pytest.approx(1.0) and out.body_limited


def test_two_robots_facing_each_other_can_each_turn_away_and_leave() -> None:
    """Stopped nose to nose at D + m (0.38 m): going straight on, both are held (each would come
    closer); whichever turns away (its law asks to), its arc is free, so they do not lock."""
    a = (0.0, 0.0, 0.0)
    b = (0.38, 0.0, math.pi)
    body_a = Body(*a)
    body_b = Body(*b)
    assert _v(*a, 0.2, 0.0, body_b) == 0.0
    assert _v(*b, 0.2, 0.0, body_a) == 0.0
    # Turned 90° in place, each drives off at full speed.
    assert _v(0.0, 0.0, math.pi / 2, 0.2, 0.0, body_b) == math.inf
    assert _v(0.38, 0.0, -math.pi / 2, 0.2, 0.0, body_a) == math.inf


def test_a_speed_the_bodies_lower_keeps_the_curvature() -> None:
    g = SafetyGuard(LIM)
    out = g.apply(0.3, 0.3, t_s=0.0, gap_m=None, pose=(0.0, 0.0, 0.0),
                  bodies=[Body(0.55, 0.02)])
    assert out.body_limited and 0.0 < out.v_mps < 0.3
    assert out.omega_radps / out.v_mps == pytest.approx(0.3 / 0.3)


def test_a_robot_crossing_from_the_side_is_yielded_to_before_it_reaches_the_arc() -> None:
    # A body 0.5 m ahead, 0.4 m to the right (off the arc: it passes it at 0.4 m), heading
    # across at 0.25 m/s: it is going to cross the arc 0.5 m ahead; the robot slows for it.
    # Standing there facing away, it does not count.
    assert _v(0, 0, 0, 0.25, 0, Body(0.5, -0.4, -math.pi / 2, 0.0)) == math.inf
    assert _v(0, 0, 0, 0.25, 0, Body(0.5, -0.4, math.pi / 2, 0.25)) < 0.25
    # The same body on the left heading away from the path: no limit.
    assert _v(0, 0, 0, 0.25, 0, Body(0.5, 0.4, math.pi / 2, 0.25)) == math.inf


def test_right_of_way_at_a_crossing_goes_to_the_body_on_the_right() -> None:
    """Two robots creeping towards the same crossing point: the one that has the other on
    its right keeps off the other's way; the other is not held by it."""
    a = (-0.37, 0.0, 0.0)  # heading +x, 0.37 m short of the crossing point
    b = (0.0, -0.45, math.pi / 2)  # heading +y, on a's right, 0.45 m short of it
    # Neither is on the other's arc; a keeps off b's way all the same, b goes.
    assert _v(*a, 0.05, 0.0, Body(*b, 0.0)) == 0.0
    assert _v(*b, 0.05, 0.0, Body(*a, 0.0)) == math.inf
    # Without b's right of way a would drive on: b's body is 0.6 m away, off a's arc.
    assert _v(*a, 0.05, 0.0, Body(0.0, -0.45, -math.pi / 2, 0.0)) == math.inf


def test_a_way_or_a_clearance_beyond_the_horizon_never_counts() -> None:
    """A crossing body far ahead on the right: its way crosses the robot's 3 m ahead, past
    the guard's horizon (0.235 m here), so it is not swept and the clearance is inf (not
    the 2.6 m to that way); the same body 0.5 m ahead is swept and holds the robot."""
    g = SafetyGuard(LIM)
    far = Body(3.0, -3.0, math.pi / 2, 0.0)
    assert g.arc_clearance_m(0, 0, 0, 0.3, 0.0, [far]) == math.inf
    near = Body(0.5, -3.0, math.pi / 2, 0.0)
    assert 0.0 < g.arc_clearance_m(0, 0, 0, 0.3, 0.0, [near]) < 0.235
    assert g.arc_clearance_m(0, 0, 0, 0.3, 0.0, [far, near]) == g.arc_clearance_m(
        0, 0, 0, 0.3, 0.0, [near])
    assert _v(0, 0, 0, 0.3, 0.0, far) == math.inf


def test_stale_bodies_are_moved_on_then_forgotten() -> None:
    # A body 0.4 m ahead driving away at 0.3 m/s: its pose 0.2 s old, it is taken 6 cm
    # farther on; 1 s or 3 s old, 15 cm (the 0.5 s extrapolation cap: its board stops it).
    g = SafetyGuard(LIM)

    def free(age_s: float) -> float:
        return g.arc_clearance_m(0, 0, 0, 0.01, 0.0, [Body(0.4, 0.0, 0.0, 0.3, age_s=age_s)])

    assert free(0.0) == pytest.approx(0.4 - 0.38)
    assert free(0.2) - free(0.0) == pytest.approx(0.06)
    assert free(1.0) - free(0.0) == pytest.approx(0.15)
    assert free(3.0) == pytest.approx(free(1.0))
    # Older than body_max_age_s (30 s) it is left out, and so is a pose that is not finite.
    assert g.arc_clearance_m(0, 0, 0, 0.01, 0.0, [Body(0.4, 0.0, age_s=31.0)]) == math.inf
    assert g.arc_clearance_m(0, 0, 0, 0.01, 0.0, [Body(0.4, 0.0, age_s=29.0)]) < 0.1
    for bad in (Body(math.nan, 0.0), Body(0.4, math.inf), Body(0.4, 0.0, 0.0, math.nan, 0.0, 0.2),
                Body(1e308, -1e308, 0.0, 1e308)):
        assert g.arc_clearance_m(0, 0, 0, 0.01, 0.0, [bad]) == math.inf


def test_the_guard_against_bodies_can_be_turned_off() -> None:
    g = SafetyGuard(GuardLimits(safety_distance_m=D_M, body_guard=False))
    out = g.apply(0.2, 0.0, t_s=0.0, gap_m=None, pose=(0.0, 0.0, 0.0), bodies=[Body(0.3, 0.0)])
    assert out.v_mps == pytest.approx(0.2) and not out.body_limited


# -- the agent -----------------------------------------------------------------------------------


def _pose(x: float, y: float, v: float, stamp_ns: int, sender: str) -> PoseEstimate:
    return PoseEstimate(pose=Pose2D(x_m=x, y_m=y, yaw_rad=0.0), twist=Twist2D(v_mps=v),
                        stamp_ns=stamp_ns, sender=sender)


def test_fleet_bodies_holds_every_other_robot_by_its_key_and_forgets_old_poses() -> None:
    net = MemoryNetwork()
    own = MemoryBus("r2", net)
    others = {r: MemoryBus(r, net) for r in ("r1", "r7")}
    bodies = FleetBodies(own, "lab", "r2", max_age_s=0.5)
    try:
        now = time.time_ns()
        own.publish(robot_key("lab", "r2", "pose"), _pose(0.0, 0.0, 0.2, now, "r2"))
        # r7 claims to be r1 in its payload: the bus's sender binding drops it (counted), so
        # no body is made of it, under either name.
        others["r7"].publish(robot_key("lab", "r7", "pose"), _pose(2.0, 1.0, 0.0, now, "r1"))
        others["r1"].publish(robot_key("lab", "r1", "pose"), _pose(1.0, 0.0, 0.2, now, "r1"))
        assert wait_until(lambda: len(bodies.bodies(time.monotonic_ns())) == 1, timeout_s=3.0)
        assert own.stats.snapshot().get("pose:sender", 0) >= 1
        others["r7"].publish(robot_key("lab", "r7", "pose"), _pose(2.0, 1.0, 0.0, now, "r7"))
        assert wait_until(lambda: len(bodies.bodies(time.monotonic_ns())) == 2, timeout_s=3.0)
        got = sorted(bodies.bodies(time.monotonic_ns()))
        assert [(b.x_m, b.y_m) for b in got] == [(1.0, 0.0), (2.0, 1.0)]
        assert all(0.0 <= b.age_s < 0.5 for b in got)
        assert bodies.bodies(time.monotonic_ns() + int(1e9)) == []
    finally:
        bodies.close()


def test_the_follower_stops_for_a_robot_that_is_not_its_predecessor() -> None:
    """r2 follows r1, which drives on 1.5 m ahead; r9, in no column, stands 0.4 m in front of
    r2 on the path. r2's guard stops it; once r9 has gone, r2 drives on."""
    net = MemoryNetwork()
    settings = AgentSettings(robot_id="r2", fleet="lab", role="follower")
    bus = MemoryBus("r2", net)
    r1 = MemoryBus("r1", net)
    r9 = MemoryBus("r9", net)
    role = FollowerRole(settings, bus, lambda stamp, arrival: None)
    try:
        role.retarget("r1")
        now_ns = time.time_ns()
        # r1's last 4 s at 0.2 m/s, ending 1.5 m ahead of r2.
        for k in range(80, -1, -1):
            r1.publish(robot_key("lab", "r1", "pose"),
                       _pose(1.5 - 0.01 * k, 0.0, 0.2, now_ns - k * 50_000_000, "r1"))
        r9.publish(robot_key("lab", "r9", "pose"), _pose(0.4, 0.0, 0.0, now_ns, "r9"))
        me, tw = Pose2D(x_m=0.0, y_m=0.0, yaw_rad=0.0), Twist2D(v_mps=0.2)
        assert wait_until(lambda: len(role._bodies.bodies(time.monotonic_ns())) == 2, timeout_s=3.0)
        role.reset_guard(0.2)
        v, _ = role.command(me, tw, extra_gap_m=0.0, now_mono_ns=time.monotonic_ns())
        v, _ = role.command(me, tw, extra_gap_m=0.0, now_mono_ns=time.monotonic_ns() + 10**8)
        assert v < 0.2 * 0.5, v
        # r9 drives off the path.
        r9.publish(robot_key("lab", "r9", "pose"), _pose(0.4, 2.0, 0.0, time.time_ns(), "r9"))
        assert wait_until(lambda: any(b.y_m == 2.0 for b in role._bodies.bodies(time.monotonic_ns())),
                          timeout_s=3.0)
        role.reset_guard(0.2)
        v, _ = role.command(me, tw, extra_gap_m=0.0, now_mono_ns=time.monotonic_ns())
        v, _ = role.command(me, tw, extra_gap_m=0.0, now_mono_ns=time.monotonic_ns() + 10**8)
        assert v > 0.1, v
    finally:
        role.close()


# -- the scenarios -------------------------------------------------------------------------------

SCENARIOS = ("hairpin", "parked", "crossing")
MIN_GAP_M = 0.15


def _min_gap(name: str, law: str, **overrides: object) -> float:
    sc = load_scenario(name)
    res = run_lockstep(sc, law, **overrides)
    per, _ = body_gaps_m(res.x_m, res.y_m, sc.robot_radius_m)
    return float(per.min())


@pytest.mark.parametrize("law", CONTROLLER_NAMES)
@pytest.mark.parametrize("name", SCENARIOS)
def test_every_law_keeps_every_body_apart_on_the_scenarios(name: str, law: str) -> None:
    assert _min_gap(name, law) >= MIN_GAP_M


# Without the guard against bodies, each law comes closer than 0.15 m on each scenario,
# except the default law on the hairpin: it tracks the path, whose legs are 0.3 m apart.
FAILS_WITHOUT = [(n, law) for n in SCENARIOS for law in CONTROLLER_NAMES
                 if (n, law) != ("hairpin", "default")]


@pytest.mark.parametrize(("name", "law"), FAILS_WITHOUT)
def test_without_the_guard_against_bodies_the_scenarios_break_the_gap(name: str,
                                                                       law: str) -> None:
    assert _min_gap(name, law, body_guard=False) < MIN_GAP_M


def test_the_default_law_passes_the_hairpin_and_the_crossing_and_waits_at_the_parked_robot(
) -> None:
    """No deadlock for the default law: every follower reaches the end of the course."""
    for name in SCENARIOS:
        sc = load_scenario(name)
        res = run_lockstep(sc, "default")
        travelled = [float(sum(math.hypot(res.x_m[i, k + 1] - res.x_m[i, k],
                                          res.y_m[i, k + 1] - res.y_m[i, k])
                               for k in range(0, res.x_m.shape[1] - 1, 1)))
                     for i in range(sc.followers + 1)]
        # Each follower covers at least 60 % of the leader's course (the parked robot and
        # the crossing column hold the column for 10-15 s of it).
        assert min(travelled[1:]) >= 0.6 * travelled[0], (name, travelled)


def test_bench_control_reports_all_pairs_gaps_with_and_without_the_body_guard() -> None:
    import json

    from typer.testing import CliRunner

    import convoy_runtime.cli.commands  # noqa: F401  (registers ``bench control``)
    from convoy_runtime.cli.main import app

    runner = CliRunner()
    gaps = {}
    for flag in ("--body-guard", "--no-body-guard"):
        res = runner.invoke(app, ["bench", "control", "--scenario", "parked", "--controller",
                                  "default", "--json", flag])
        assert res.exit_code == 0, res.output
        out = json.loads(res.output)
        assert out["body_guard"] is (flag == "--body-guard")
        # The parked robot (index 5) is in no follower's row, but in the all-pairs figure.
        assert out["min_gap_all_m"] == pytest.approx(min(r["min_gap_m"] for r in out["robots"]))
        gaps[flag] = (out["min_gap_all_m"], out["min_gap_pair"])
    assert gaps["--body-guard"][0] >= MIN_GAP_M
    assert gaps["--no-body-guard"][0] < 0.0 and 5 in gaps["--no-body-guard"][1]


def test_the_predecessors_pose_is_decoded_once_and_is_a_body_while_followed_and_after() -> None:
    """The follower's own subscription decodes r1's poses; the fleet-wide one leaves r1 out
    while r2 follows it, and takes it back once r2 follows another robot."""
    net = MemoryNetwork()
    settings = AgentSettings(robot_id="r2", fleet="lab", role="follower")
    bus = MemoryBus("r2", net)
    r1 = MemoryBus("r1", net)
    role = FollowerRole(settings, bus, lambda stamp, arrival: None)
    try:
        role.retarget("r1")
        before = bus.stats.received
        r1.publish(robot_key("lab", "r1", "pose"), _pose(1.0, 0.0, 0.2, time.time_ns(), "r1"))
        assert wait_until(lambda: len(role._bodies.bodies(time.monotonic_ns())) == 1,
                          timeout_s=3.0)
        # r1's pose reached the history too, through the one subscription that decoded it.
        assert wait_until(lambda: role.predecessor_age_s(time.monotonic_ns()) < 3.0,
                          timeout_s=3.0)
        assert bus.stats.received - before == 1
        [body] = role._bodies.bodies(time.monotonic_ns())
        assert (body.x_m, body.y_m, body.v_mps) == (1.0, 0.0, 0.2)
        role.retarget("r3")
        before = bus.stats.received
        r1.publish(robot_key("lab", "r1", "pose"), _pose(3.0, 0.0, 0.0, time.time_ns(), "r1"))
        assert wait_until(lambda: [b.x_m for b in role._bodies.bodies(time.monotonic_ns())]
                          == [3.0], timeout_s=3.0)
        assert bus.stats.received - before == 1
    finally:
        role.close()
