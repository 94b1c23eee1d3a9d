"""The demo's live table keeps robot, role, state and faults whole in an 80-column terminal."""

from __future__ import annotations

import time

import pytest
from rich.console import Console

from convoy_runtime.tools.demo import _table
from convoy_runtime.tools.launch import FleetView
from convoy_runtime.tools.report import Track
from protocols.messages import RobotState, RobotStatus, Role


@pytest.mark.parametrize("width", [80, 120])
def test_the_live_table_fits_the_terminal(width: int) -> None:
    view = FleetView()
    for i in range(3):
        rid = f"r{i}"
        view.status[rid] = RobotStatus(
            robot_id=rid, role=Role.LEADER if i == 0 else Role.FOLLOWER, index=i,
            state=RobotState.DEGRADED if i == 2 else RobotState.RUNNING,
            gap_m=None if i == 0 else 0.25, link_ages_s={} if i == 0 else {"predecessor": 0.02},
            faults=("predecessor:stale", "control:loop_stall") if i == 2 else ())
        view.status_mono_s[rid] = time.monotonic()
        view.tracks[rid] = Track(rid, [0.0], [13.25], [-1.5], [0.0], [0.15])
    console = Console(width=width, record=True)
    console.print(_table(view, ["r0", "r1", "r2", "r3"], 12.0, "course 10/39 s", width))
    text = console.export_text()
    assert "…" not in text and max(len(line) for line in text.splitlines()) <= width
    for cell in ("leader", "follower", "DEGRADED", "RUNNING", "starting", "0.25", "0.15",
                 "predecessor:stale", "control:loop_stall"):
        assert cell in text, cell
    assert ("13.25" in text) == (width >= 96)
