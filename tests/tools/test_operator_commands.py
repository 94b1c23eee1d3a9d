"""``convoy estop / hold / resume / goal``: orders are sent, repeated and confirmed."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from convoy_runtime.engine.bus import MemoryBus, MemoryNetwork, Received
from convoy_runtime.tools.operator import OperatorError
from convoy_runtime.tools.operator.commands import (
    goals_by_name,
    goals_from_xy,
    send_goals,
    send_order,
)
from protocols.keys import fleet_key, robot_key
from protocols.messages import (
    GoalList,
    GoalState,
    GoalStatus,
    OperatorAction,
    OperatorCommand,
    RobotState,
    RobotStatus,
    Role,
)

FLEET = "lab"


class FakeRobot:
    """Answers operator commands with a status in the new state (as an agent does)."""

    def __init__(self, bus: MemoryBus, rid: str, *, deaf: bool = False) -> None:
        self.bus, self.rid, self.deaf = bus, rid, deaf
        self.state = RobotState.RUNNING
        self.heard: list[OperatorCommand] = []
        bus.declare_token(robot_key(FLEET, rid, "alive"))
        bus.subscribe(fleet_key(FLEET, "operator"), OperatorCommand, self._on)

    def _on(self, rec: Received[OperatorCommand]) -> None:
        if not rec.msg.applies_to(self.rid):
            return
        self.heard.append(rec.msg)
        if self.deaf:
            return
        self.state = {OperatorAction.ESTOP: RobotState.ESTOP, OperatorAction.HOLD:
                      RobotState.HOLD, OperatorAction.RESUME: RobotState.RUNNING}[rec.msg.action]
        # Publish from another thread, later, as a real robot's 2 Hz status would.
        threading.Timer(0.05, self.publish).start()

    def publish(self) -> None:
        self.bus.publish(robot_key(FLEET, self.rid, "status"), RobotStatus(
            robot_id=self.rid, role=Role.FOLLOWER, state=self.state, index=1))


@pytest.fixture
def net() -> MemoryNetwork:
    return MemoryNetwork()


@pytest.mark.timeout(20)
def test_estop_of_every_robot_is_confirmed(net: MemoryNetwork) -> None:
    robots = [FakeRobot(MemoryBus(rid, net), rid) for rid in ("r0", "r1")]
    result = send_order(MemoryBus("operator", net), FLEET, OperatorAction.ESTOP, timeout_s=3.0)
    assert result.ok, result
    assert sorted(result.confirmed) == ["r0", "r1"]
    assert all(r.state is RobotState.ESTOP and r.heard for r in robots)
    assert "estop" in robots[0].heard[0].reason


@pytest.mark.timeout(20)
def test_hold_and_resume_address_only_the_named_robots(net: MemoryNetwork) -> None:
    r0, r1 = (FakeRobot(MemoryBus(rid, net), rid) for rid in ("r0", "r1"))
    op = MemoryBus("operator", net)
    result = send_order(op, FLEET, OperatorAction.HOLD, targets=("r1",), timeout_s=3.0)
    assert result.ok and result.confirmed == ["r1"]
    assert r1.state is RobotState.HOLD and r0.state is RobotState.RUNNING and not r0.heard
    result = send_order(op, FLEET, OperatorAction.RESUME, targets=("r1",), timeout_s=3.0)
    assert result.ok and r1.state is RobotState.RUNNING


@pytest.mark.timeout(20)
def test_an_unconfirmed_order_is_repeated_and_reported(net: MemoryNetwork) -> None:
    deaf = FakeRobot(MemoryBus("r0", net), "r0", deaf=True)
    deaf.publish()
    result = send_order(MemoryBus("operator", net), FLEET, OperatorAction.ESTOP,
                        targets=("r0", "ghost"), timeout_s=2.0)
    assert not result.ok
    assert result.unconfirmed == ["r0"] and result.absent == ["ghost"]
    assert result.sends >= 2 and len(deaf.heard) == result.sends


def test_goals_resolve_from_the_shipped_map_and_files(tmp_path: Path) -> None:
    goals = goals_by_name(["B", "A"])
    assert [(g.name, g.x_m, g.y_m) for g in goals.goals] == [("B", 5.0, 3.8), ("A", 5.0, 1.0)]
    with pytest.raises(OperatorError, match="known: A, B, C, D"):
        goals_by_name(["Z"])
    custom = tmp_path / "goals.toml"
    custom.write_text('[[goal]]\nname = "dock"\nx_m = 1.5\ny_m = -0.5\ntolerance_m = 0.1\n')
    assert goals_by_name(["dock"], custom).goals[0].tolerance_m == 0.1
    xy = goals_from_xy(["1.0,2.0", "3.5,0.5"])
    assert [(g.name, g.x_m, g.y_m) for g in xy.goals] == [("P1", 1.0, 2.0), ("P2", 3.5, 0.5)]
    with pytest.raises(OperatorError, match="X,Y"):
        goals_from_xy(["1.0;2.0"])


@pytest.mark.timeout(20)
def test_goals_are_confirmed_by_the_planner(net: MemoryNetwork) -> None:
    planner = MemoryBus("offboard", net)
    planner.declare_token(fleet_key(FLEET, "offboard/alive"))
    received: list[GoalList] = []

    def on_goals(rec: Received[GoalList]) -> None:
        received.append(rec.msg)
        planner.publish(fleet_key(FLEET, "goal_status"), GoalStatus(
            goal_name=rec.msg.goals[0].name, state=GoalState.ACTIVE))

    planner.subscribe(fleet_key(FLEET, "goals"), GoalList, on_goals)
    result = send_goals(MemoryBus("operator", net), FLEET, goals_by_name(["A", "B"]))
    assert result.accepted and result.offboard_present and result.state == "active"
    assert [g.name for g in received[0].goals] == ["A", "B"]

    alone = MemoryNetwork()
    result = send_goals(MemoryBus("operator", alone), FLEET, goals_by_name(["A"]),
                        timeout_s=2.0)
    assert not result.accepted and not result.offboard_present and result.sends >= 2
