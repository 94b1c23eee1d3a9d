"""``convoy status``: the board's logic on a memory bus, and the command against a live convoy."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest
from rich.console import Console

from convoy_runtime.engine.bus import MemoryBus, MemoryNetwork
from convoy_runtime.tools.operator.status import (
    StatusBoard,
    render_table,
    snapshot_json,
    summary_line,
)
from protocols.keys import fleet_key, robot_key
from protocols.messages import (
    Column,
    ConvoyTopology,
    Pose2D,
    PoseEstimate,
    RobotState,
    RobotStatus,
    Role,
    Twist2D,
)
from tests.operator_run import ROBOTS, shared_live_run

FLEET = "lab"


def _status(rid: str, index: int, state: RobotState, **kw: object) -> RobotStatus:
    return RobotStatus(robot_id=rid, role=Role.LEADER if index == 0 else Role.FOLLOWER,
                       state=state, index=index, sender=rid, **kw)  # type: ignore[arg-type]


@pytest.fixture
def fleet() -> tuple[MemoryBus, MemoryBus]:
    net = MemoryNetwork()
    return MemoryBus("robots", net), MemoryBus("operator", net)


def test_board_lists_present_robots_in_convoy_order(fleet: tuple[MemoryBus, MemoryBus]) -> None:
    robots, op = fleet
    with StatusBoard(op, FLEET) as board:
        tokens = {rid: robots.declare_token(robot_key(FLEET, rid, "alive"))
                  for rid in ("b", "a", "c")}
        robots.publish(fleet_key(FLEET, "topology"), ConvoyTopology(
            version=3, columns=(Column(robots=("c", "a", "b")),)))
        robots.publish(robot_key(FLEET, "a", "status"), _status(
            "a", 1, RobotState.DEGRADED, gap_m=0.31, predecessor="c",
            link_ages_s={"predecessor": 0.7}, faults=("predecessor_stale",), recoveries=2))
        robots.publish(robot_key(FLEET, "a", "pose"), PoseEstimate(
            pose=Pose2D(x_m=1.5, y_m=-2.0, yaw_rad=0.5), twist=Twist2D(v_mps=0.12)))
        snap = board.snapshot()
        assert [r.robot_id for r in snap.robots] == ["c", "a", "b"]
        a = snap.row("a")
        assert a is not None and a.present
        assert (a.role, a.index, a.state, a.gap_m) == ("follower", 1, "DEGRADED", 0.31)
        assert (a.x_m, a.y_m, a.v_mps) == (1.5, -2.0, 0.12)
        assert a.predecessor == "c" and a.predecessor_age_s == 0.7
        assert a.faults == ("predecessor_stale",)
        assert a.recoveries == 2
        assert a.pose_age_s is not None and 0.0 <= a.pose_age_s < 1.0
        assert snap.row("b") is not None and snap.row("b").state is None  # type: ignore[union-attr]
        assert snap.topology_version == 3
        assert not snap.offboard_present

        tokens["b"].close()
        offboard = robots.declare_token(fleet_key(FLEET, "offboard/alive"))
        snap = board.snapshot(include_absent=True)
        assert snap.offboard_present
        assert snap.absent(["a", "b", "ghost"]) == ["b", "ghost"]
        assert [r.robot_id for r in board.snapshot().robots] == ["c", "a"]
        offboard.close()
        assert not board.snapshot().offboard_present


def test_board_ignores_other_fleets_and_fleet_tokens(fleet: tuple[MemoryBus, MemoryBus]) -> None:
    robots, op = fleet
    with StatusBoard(op, FLEET) as board:
        robots.declare_token(robot_key("other", "x", "alive"))
        robots.declare_token(fleet_key(FLEET, "world/alive"))
        robots.publish(robot_key("other", "x", "status"), _status("x", 0, RobotState.RUNNING))
        assert board.snapshot().robots == ()


def test_table_json_and_summary_show_every_robot(fleet: tuple[MemoryBus, MemoryBus]) -> None:
    robots, op = fleet
    with StatusBoard(op, FLEET) as board:
        for i, rid in enumerate(("r0", "r1")):
            robots.declare_token(robot_key(FLEET, rid, "alive"))
            robots.publish(robot_key(FLEET, rid, "status"),
                           _status(rid, i, RobotState.RUNNING, recoveries=7 * i))
        snap = board.snapshot()
    console = Console(width=250, record=True)
    console.print(render_table(snap))
    text = console.export_text()
    assert "r0" in text and "r1" in text and "RUNNING" in text and "offboard service" in text
    assert "recoveries" in text
    r1_line = next(line for line in text.splitlines() if line.lstrip("│ ").startswith("r1"))
    assert " 7 " in r1_line
    data = snapshot_json(snap)
    assert [r["robot_id"] for r in data["robots"]] == ["r0", "r1"]
    assert [r["recoveries"] for r in data["robots"]] == [0, 7]
    assert summary_line(snap) == "fleet lab: 2 robot(s) (2 RUNNING); offboard service absent"


def test_wait_for_times_out_on_an_absent_robot(fleet: tuple[MemoryBus, MemoryBus]) -> None:
    _, op = fleet
    with StatusBoard(op, FLEET) as board:
        assert not board.wait_for(["ghost"], timeout_s=0.1)


@pytest.mark.integration
@pytest.mark.timeout(150)
def test_status_against_a_running_convoy(tmp_path_factory: pytest.TempPathFactory) -> None:
    run = shared_live_run(Path(tmp_path_factory.getbasetemp()) / "operator-run")
    assert run.status_rc == 0, run.status
    rows = {r["robot_id"]: r for r in run.status["robots"]}
    assert sorted(rows) == ROBOTS
    for index, rid in enumerate(ROBOTS):
        row = rows[rid]
        assert row["present"] and row["state"] == "RUNNING", row
        assert row["index"] == index
        assert row["role"] == ("leader" if index == 0 else "follower")
        assert row["pose_age_s"] is not None and row["pose_age_s"] < 1.0
        assert row["x_m"] is not None and row["v_mps"] is not None
        if index > 0:
            assert row["predecessor"] == ROBOTS[index - 1]
            assert row["predecessor_age_s"] is not None and row["predecessor_age_s"] < 0.5
            assert row["gap_m"] is not None and row["gap_m"] > 0.15
    assert run.status["absent"] == []
    assert run.status["offboard_present"] is False
    assert run.absent_rc == 1
    assert "ghost" in run.absent_stderr and "not present" in run.absent_stderr


@pytest.mark.timeout(30)
def test_status_without_router_names_the_cause() -> None:
    import subprocess
    import sys

    from tests.conftest import REPO_ROOT, free_port, subprocess_env

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    done = subprocess.run([sys.executable, "-m", "convoy_runtime.cli", "status", "--connect",
                           endpoint], capture_output=True, text=True, timeout=25,
                          env=subprocess_env(), cwd=REPO_ROOT, check=False)
    assert done.returncode == 3
    assert f"no router at {endpoint}" in done.stderr and "convoy router" in done.stderr


def _wide_snapshot(fleet: tuple[MemoryBus, MemoryBus]) -> Any:
    robots, op = fleet
    with StatusBoard(op, FLEET) as board:
        for i, rid in enumerate(("r0", "r1", "r10")):
            robots.declare_token(robot_key(FLEET, rid, "alive"))
            faults = ("predecessor:stale", "control:loop_stall") if i == 1 else ()
            robots.publish(robot_key(FLEET, rid, "status"), _status(
                rid, i, RobotState.DEGRADED if i == 1 else RobotState.RUNNING,
                gap_m=None if i == 0 else 0.31 + i, faults=faults, recoveries=3 * i,
                predecessor=None if i == 0 else "r0",
                link_ages_s={} if i == 0 else {"predecessor": 0.07}))
            robots.publish(robot_key(FLEET, rid, "pose"), PoseEstimate(
                pose=Pose2D(x_m=12.25 + i, y_m=-20.5, yaw_rad=-3.14), twist=Twist2D(v_mps=0.18)))
        return board.snapshot()


@pytest.mark.parametrize("width", [80, 120])
def test_the_key_columns_stay_whole_in_a_narrow_terminal(
        fleet: tuple[MemoryBus, MemoryBus], width: int) -> None:
    snap = _wide_snapshot(fleet)
    console = Console(width=width, record=True)
    console.print(render_table(snap, width=width))
    text = console.export_text()
    lines = text.splitlines()
    assert max(len(line) for line in lines) <= width
    assert "…" not in text
    rows = {line.split("│")[1].strip(): line for line in lines
            if line.startswith("│") and line.split("│")[1].strip()}
    assert sorted(rows) == ["r0", "r1", "r10"]
    # Robot, role, state, speed, gap, the two data ages and each fault, whole.
    r1 = [cell.strip() for cell in rows["r1"].split("│")]
    for cell in ("r1", "follower", "DEGRADED", "0.18", "1.31"):
        assert cell in r1, (cell, rows["r1"])
    assert any(re.fullmatch(r"0\.\d\d/0\.07", c) for c in r1), rows["r1"]
    assert "leader" in rows["r0"] and "RUNNING" in rows["r0"]
    assert "predecessor:stale" in text and "control:loop_stall" in text
    caption = " ".join(text.split())
    if width == 80:
        assert "x (m)" not in text and "not shown at 80 columns" in caption
        assert "x, y" in caption
    else:
        # The extra width brings index, position and the robot ahead back.
        assert "13.25" in rows["r1"] and "-20.50" in rows["r1"]
        assert "r0" in [cell.strip() for cell in rows["r1"].split("│")]  # the robot ahead
        assert " 1 " in rows["r1"]  # index
        assert "not shown at 120 columns: yaw, recoveries" in caption


def test_without_a_width_every_column_shows(fleet: tuple[MemoryBus, MemoryBus]) -> None:
    console = Console(width=250, record=True)
    console.print(render_table(_wide_snapshot(fleet)))
    text = console.export_text()
    for header in ("index", "yaw", "ahead", "recoveries", "faults"):
        assert header in text
    assert "not shown" not in text
