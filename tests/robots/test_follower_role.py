"""The follower's bus shell: a predecessor whose pose is a prediction is kept further off.

A robot resumed from a pose stored by a process that ended unannounced reports
``pose:predicted`` in its status until an operator sets its pose; the robot behind it then
keeps ``PREDICTED_GAP_MARGIN_M`` more gap, as the resumed robot does to the one ahead of it.
"""

from __future__ import annotations

import time

import pytest

from convoy_runtime.engine.bus import MemoryBus, MemoryNetwork
from convoy_runtime.engine.config import AgentSettings
from protocols.keys import robot_key
from protocols.messages import (
    Pose2D,
    RobotState,
    RobotStatus,
    Role,
    Twist2D,
)
from robots.follower import FollowerRole
from robots.pose_store import POSE_PREDICTED, PREDICTED_GAP_MARGIN_M
from tests.conftest import wait_until
from tests.follower_run import follower_behind, speed_after_two_ticks

pytestmark = pytest.mark.timeout(60)


def _speed_behind(r1_faults: tuple[str, ...]) -> tuple[float, float]:
    """r2's speed two ticks after it sees r1 0.6 m ahead (centres) at 0.1 m/s, where the
    distance guard limits it, with r1's status reporting ``r1_faults``; and the margin r2
    keeps to r1."""
    with follower_behind(ahead_m=0.6, v_mps=0.1) as (role, r1):
        r1.publish(robot_key("lab", "r1", "status"), RobotStatus(
            robot_id="r1", role=Role.FOLLOWER, state=RobotState.RUNNING, faults=r1_faults,
            sender="r1"))
        expected = PREDICTED_GAP_MARGIN_M if POSE_PREDICTED in r1_faults else 0.0
        assert wait_until(lambda: role._predecessor_margin_m == expected, timeout_s=5.0)
        return speed_after_two_ticks(role, 0.3), role._predecessor_margin_m


def test_a_predecessor_with_a_predicted_pose_is_kept_further_off() -> None:
    v_known, margin_known = _speed_behind(())
    v_predicted, margin_predicted = _speed_behind((POSE_PREDICTED,))
    assert margin_known == 0.0 and margin_predicted == PREDICTED_GAP_MARGIN_M
    # The guard sees r1 0.1 m nearer: it lets r2 drive slower.
    assert 0.0 <= v_predicted < v_known, (v_predicted, v_known)


def test_other_faults_do_not_widen_the_gap() -> None:
    v_known, _ = _speed_behind(())
    v_obstacle, margin = _speed_behind(("obstacle:ahead",))
    assert margin == 0.0 and v_obstacle == pytest.approx(v_known, abs=0.02)


def test_a_path_point_past_the_wires_range_is_not_handed_down(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A yaw rate of 16.8 rad/s read off a sharp bend once made the Twist2D of the reference
    raise in the control tick, and the follower's agent exit: now that tick hands nothing down
    and the next valid point goes down again."""
    from convoy_runtime.engine.control import PathPoint
    from convoy_runtime.engine.follower import FollowerCore, FollowerStep

    points = iter([PathPoint(1.0, 0.0, 0.0, 0.2, 16.8), PathPoint(1.0, 0.0, 0.0, 0.2, 0.5)])

    def step(self: FollowerCore, tick: object) -> FollowerStep:
        return FollowerStep(0.2, 0.0, reference=next(points), gap_m=1.0, held=False,
                            settled=False)

    monkeypatch.setattr(FollowerCore, "step", step)
    net = MemoryNetwork()
    bus = MemoryBus("r2", net)
    role = FollowerRole(AgentSettings(robot_id="r2", fleet="lab", role="follower"), bus,
                        lambda stamp, arrival: None)
    try:
        me, tw = Pose2D(), Twist2D(v_mps=0.2)
        assert role.command(me, tw, extra_gap_m=0.0, now_mono_ns=time.monotonic_ns()) == (
            0.2, 0.0)
        assert role.reference is None and role.refused_references == 1
        role.command(me, tw, extra_gap_m=0.0, now_mono_ns=time.monotonic_ns())
        assert role.reference is not None and role.reference.twist.omega_radps == 0.5
    finally:
        role.close()
        bus.close()


def test_the_path_point_becomes_a_message_after_the_command_when_asked_for(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The agent sends SET_WHEELS before it asks for the tick's reference: the command
    returns without building the message, which is built once, on the first ask."""
    import robots.follower as follower_module
    from convoy_runtime.engine.control import PathPoint
    from convoy_runtime.engine.follower import FollowerCore, FollowerStep

    def step(self: FollowerCore, tick: object) -> FollowerStep:
        return FollowerStep(0.2, 0.0, reference=PathPoint(1.0, 0.5, 0.1, 0.2, 0.3), gap_m=1.0,
                            held=False, settled=False)

    built: list[object] = []
    real = follower_module.PathReference

    def counting(**kwargs: object) -> object:
        built.append(kwargs)
        return real(**kwargs)

    monkeypatch.setattr(FollowerCore, "step", step)
    monkeypatch.setattr(follower_module, "PathReference", counting)
    bus = MemoryBus("r2", MemoryNetwork())
    role = FollowerRole(AgentSettings(robot_id="r2", fleet="lab", role="follower"), bus,
                        lambda stamp, arrival: None)
    try:
        role.command(Pose2D(), Twist2D(v_mps=0.2), extra_gap_m=0.0,
                     now_mono_ns=time.monotonic_ns())
        assert built == []
        ref = role.reference
        assert ref is not None and (ref.pose.x_m, ref.pose.y_m, ref.twist.omega_radps) == (
            1.0, 0.5, 0.3)
        assert role.reference is ref and len(built) == 1 and role.refused_references == 0
    finally:
        role.close()
        bus.close()
