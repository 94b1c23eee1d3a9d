"""Tests for the follower laws, the registry and the paper's steady-state circle."""

from __future__ import annotations

import math

import pytest

from convoy_runtime.engine.control import CONTROLLER_NAMES, FollowerInputs, make_controller
from convoy_runtime.engine.control.history import Coverage
from convoy_runtime.engine.errors import ConfigError
from convoy_runtime.tools.bench.control import steady_state_radii
from convoy_runtime.tools.sim.scenario import load_scenario

pytestmark = pytest.mark.timeout(20)


def test_registry_and_errors() -> None:
    assert set(CONTROLLER_NAMES) == {"paper", "direct", "default"}
    with pytest.raises(ConfigError, match="unknown controller"):
        make_controller("nope", delay_s=1.0)
    with pytest.raises(ConfigError, match="'k9'"):
        make_controller("paper", delay_s=1.0, k9=2.0)
    with pytest.raises(ConfigError, match="delay_s"):
        make_controller("paper")


def test_paper_law_is_equation_4() -> None:
    ctrl = make_controller("paper", delay_s=1.0, k1=2.0, k2=3.0, v_max_mps=100.0,
                           omega_max_radps=100.0, a_max_mps2=1e6, alpha_max_radps2=1e6)
    ctrl.history.add(0.0, 1.0, 0.5, 0.4, 1.0, 0.0)
    ctrl.history.add(2.0, 9.0, 9.0, 0.4, 1.0, 0.0)
    yaw = 0.1
    cmd = ctrl.step(FollowerInputs(0.0, 0.0, yaw), 1.0)  # reference at t - T = 0
    assert cmd.raw_v_mps == pytest.approx(2.0 * (1.0 * math.cos(yaw) + 0.5 * math.sin(yaw)))
    assert cmd.raw_omega_radps == pytest.approx(3.0 * 0.3)
    assert cmd.coverage is Coverage.INSIDE


def test_empty_history_stops() -> None:
    ctrl = make_controller("default", delay_s=1.0)
    cmd = ctrl.step(FollowerInputs(0.0, 0.0, 0.0), 0.0)
    assert cmd.stale and cmd.v_mps == 0.0


@pytest.mark.parametrize("name", CONTROLLER_NAMES)
def test_every_law_tracks_a_straight_line(name: str) -> None:
    ctrl = make_controller(name, delay_s=2.0, v_max_mps=0.3, a_max_mps2=10.0)
    for k in range(-200, 1):
        ctrl.history.add(k * 0.02, 0.2 * k * 0.02 + 0.4, 0.0, 0.0, 0.2, 0.0)
    # The paper's law settles v / k1 behind the reference (its known extra lag of 1/k1).
    x0 = -0.2 if name == "paper" else 0.0
    cmd = ctrl.step(FollowerInputs(x0, 0.0, 0.0, 0.2, 0.0), 0.0)
    assert cmd.v_mps == pytest.approx(0.2, abs=0.05)
    assert abs(cmd.omega_radps) < 1e-6


def test_clock_offset_changes_nothing() -> None:
    """Stamps and "now" on the predecessor's time line: a shifted clock gives the same output."""
    outs = []
    for offset in (0.0, 0.2):
        ctrl = make_controller("default", delay_s=1.0)
        for k in range(100):
            t = k * 0.02
            ctrl.history.add(t + offset, 0.2 * t, 0.05 * t * t, 0.1 * t, 0.2, 0.1)
        outs.append(ctrl.step(FollowerInputs(0.1, 0.0, 0.0, 0.2, 0.0), 1.98 + offset))
    assert outs[0].raw_v_mps == pytest.approx(outs[1].raw_v_mps)
    assert outs[0].raw_omega_radps == pytest.approx(outs[1].raw_omega_radps)


def test_paper_steady_state_radius_matches_formula() -> None:
    """On a circle each follower of law (4) settles on R·(k1/ω)·sin(ω/k2) (lockstep harness)."""
    sc = load_scenario("figure8").model_copy(update={"followers": 2})
    out = steady_state_radii(sc, 0.1, circle_s=600.0)
    assert out["radius_m"][0] == pytest.approx(50.0, abs=1e-6)
    expected_1 = 50.0 * (1.0 / 0.1) * math.sin(0.1 / 1.0)
    assert out["radius_m"][1] == pytest.approx(expected_1, abs=0.01)
    for err in out["error_m"]:
        assert abs(err) < 0.01


def _straight(ctrl, *, y_ref: float | None = None, n: int = 200) -> None:
    """A predecessor driving +x at 0.2 m/s along y = 0, up to t = 0; with ``y_ref`` each sample
    also carries a reference on the line y = y_ref."""
    from convoy_runtime.engine.control import PathPoint

    for k in range(-n, 1):
        t = k * 0.02
        ref = None if y_ref is None else PathPoint(0.2 * t + 0.4, y_ref, 0.0, 0.2, 0.0)
        ctrl.add(t, 0.2 * t + 0.4, 0.0, 0.0, 0.2, 0.0, ref)


def test_which_stream_a_controller_tracks() -> None:
    assert make_controller("default", delay_s=2.0).follows == "path"
    assert make_controller("paper", delay_s=2.0).follows == "pose"
    assert make_controller("direct", delay_s=2.0).follows == "pose"
    assert make_controller("default", delay_s=2.0, follows="pose").follows == "pose"
    with pytest.raises(ConfigError, match="follows"):
        make_controller("default", delay_s=2.0, follows="leader")
    with pytest.raises(ConfigError, match="reference_tolerance_m"):
        make_controller("default", delay_s=2.0, reference_tolerance_m=0.0)
    # A path follower stores the broadcast references, a pose follower the poses.
    path = make_controller("default", delay_s=2.0)
    pose = make_controller("default", delay_s=2.0, follows="pose")
    for ctrl in (path, pose):
        _straight(ctrl, y_ref=0.05)
    assert path.history.at(-1.0).y_m == pytest.approx(0.05)
    assert pose.history.at(-1.0).y_m == pytest.approx(0.0)
    # With no reference in the samples (the leader's poses) both track the poses.
    plain = make_controller("default", delay_s=2.0)
    _straight(plain)
    assert plain.history.at(-1.0).y_m == pytest.approx(0.0)


def test_the_reference_a_step_hands_down() -> None:
    ctrl = make_controller("default", delay_s=2.0, v_max_mps=0.3, a_max_mps2=10.0)
    _straight(ctrl)
    # On the path, 2 s behind: the reference is the predecessor's pose at t - T, with its speed.
    cmd = ctrl.step(FollowerInputs(0.0, 0.0, 0.0, 0.2, 0.0), 0.0)
    assert cmd.reference is not None
    assert (cmd.reference.x_m, cmd.reference.y_m) == pytest.approx((0.0, 0.0), abs=1e-3)
    assert cmd.reference.v_mps == pytest.approx(0.2, rel=1e-3)
    assert cmd.reference.omega_radps == pytest.approx(0.0, abs=1e-6)
    # Held back 0.3 m behind that point, 2 cm off the path: the point abreast of it, at the
    # speed it drives, so the robot behind keeps its time gap to where this robot is.
    cmd = ctrl.step(FollowerInputs(-0.3, 0.02, 0.0, 0.1, 0.0), 0.02)
    assert cmd.reference is not None
    assert (cmd.reference.x_m, cmd.reference.y_m) == pytest.approx((-0.3, 0.0), abs=1e-3)
    assert cmd.reference.v_mps == pytest.approx(0.1)
    # Slowed by the guard, on the path: the same.
    close = make_controller("default", delay_s=2.0, v_max_mps=0.3, a_max_mps2=10.0)
    _straight(close)
    cmd = close.step(FollowerInputs(0.0, 0.0, 0.0, 0.2, 0.0, gap_m=0.1), 0.0)
    assert cmd.gap_limited and cmd.reference is not None
    assert (cmd.reference.x_m, cmd.reference.y_m) == pytest.approx((0.0, 0.0), abs=1e-3)
    # Off the path by more than the tolerance: its pose goes down instead.
    assert ctrl.step(FollowerInputs(-0.3, 0.15, 0.0, 0.1, 0.0), 0.04).reference is None
    # Steering to the scheduled point (no projection), held back: no reference.
    sched = make_controller("default", delay_s=2.0, v_max_mps=0.3, a_max_mps2=10.0,
                            project=False)
    _straight(sched)
    assert sched.step(FollowerInputs(-0.3, 0.0, 0.0, 0.2, 0.0), 0.0).reference is None
    cmd = sched.step(FollowerInputs(0.0, 0.0, 0.0, 0.2, 0.0, gap_m=0.1), 0.02)
    assert cmd.gap_limited and cmd.reference is None
    # ``direct`` chases the predecessor itself: it tracks no point of a path.
    direct = make_controller("direct", delay_s=2.0)
    _straight(direct)
    assert direct.step(FollowerInputs(0.0, 0.0, 0.0, 0.2, 0.0), 0.0).reference is None


def test_the_guard_measures_to_the_predecessor_not_its_reference() -> None:
    """References 3 m ahead of a predecessor that stands 0.32 m in front: the guard slows."""
    from convoy_runtime.engine.control import PathPoint

    ctrl = make_controller("default", delay_s=2.0, safety_distance_m=0.3, v_max_mps=0.3,
                           a_max_mps2=10.0)
    for k in range(-200, 1):
        t = k * 0.02
        ctrl.add(t, 0.32, 0.0, 0.0, 0.0, 0.0, PathPoint(0.2 * t + 3.4, 0.0, 0.0, 0.2, 0.0))
    cmd = ctrl.step(FollowerInputs(0.0, 0.0, 0.0, 0.2, 0.0), 0.0)
    assert cmd.raw_v_mps > 1.0
    assert cmd.gap_limited and cmd.v_mps < 0.05


def _circle(ctrl, *, radius_m: float = 0.5, v_mps: float = 0.2, n: int = 300) -> None:
    """A predecessor driving a left circle of ``radius_m`` around (0, radius_m) from (0, 0)
    (heading +x) at ``v_mps``, up to t = 0; its sample at ``-n·0.02`` s is at the origin."""
    w = v_mps / radius_m
    for k in range(-n, 1):
        t = k * 0.02
        a = w * (t + n * 0.02)
        ctrl.add(t, radius_m * math.sin(a), radius_m * (1.0 - math.cos(a)), a, v_mps, w)


def test_a_robot_behind_its_schedule_steers_along_the_path_not_across_it() -> None:
    """On a 0.5 m circle, 0.25 m of arc behind the scheduled point (held back by the guard,
    say), on the path and along it: the default law turns with the circle and speeds up to
    catch up; aiming at the scheduled point instead cuts the chord."""
    radius, v = 0.5, 0.2
    cmds = {}
    for project in (True, False):
        ctrl = make_controller("default", delay_s=2.0, project=project, v_max_mps=0.5,
                               omega_max_radps=5.0, a_max_mps2=100.0, alpha_max_radps2=100.0)
        _circle(ctrl, radius_m=radius, v_mps=v)
        a = v / radius * (6.0 - 2.0) - 0.25 / radius  # 2 s behind the newest, 0.25 m short
        own = FollowerInputs(radius * math.sin(a), radius * (1.0 - math.cos(a)), a, v, v / radius)
        cmds[project] = ctrl.step(own, 0.0)
    on_path = cmds[True]
    assert on_path.raw_omega_radps == pytest.approx(v / radius, rel=0.05)
    assert on_path.raw_v_mps == pytest.approx(v + 0.25, rel=0.05)  # kx = 1/s on 0.25 m
    # The chord to a point 0.5 rad further round: a yaw rate well above the circle's.
    assert cmds[False].raw_omega_radps > 1.5 * v / radius
    # It hands down where it is on the circle, not the scheduled point 0.25 m ahead.
    assert on_path.reference is not None
    assert (on_path.reference.x_m, on_path.reference.y_m) == pytest.approx(
        (own.x_m, own.y_m), abs=2e-3)
