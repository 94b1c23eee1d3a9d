"""The demo's course progress: the leader's own course clock when its status has one."""

from __future__ import annotations

import pytest

from convoy_runtime.tools.demo import _phase
from convoy_runtime.tools.launch import FleetView
from convoy_runtime.tools.report import Track
from protocols.messages import RobotState, RobotStatus, Role

pytestmark = pytest.mark.timeout(20)


def _view(course_s: float | None, *, standing: bool = True) -> FleetView:
    """The leader moved from t = 1 s to t = 40 s of simulated time and stands now (or not)."""
    live = FleetView()
    for rid in ("r0", "r1"):
        track = Track(rid)
        for k in range(0, 41):
            moving = 1 <= k < 40 or not standing
            track.add(float(k), 0.1 * k, 0.0, 0.0, 0.15 if moving else 0.0)
        live.tracks[rid] = track
    live.status["r0"] = RobotStatus(robot_id="r0", role=Role.LEADER, state=RobotState.RUNNING,
                                    course_s=course_s)
    return live


def test_the_course_is_done_by_the_leaders_course_clock() -> None:
    # 39 s since the leader first moved, a 30 s course: by the wall clock it is done; but the
    # leader's course clock (held for 12 s by a HOLD, say) says 27 s, so the demo goes on.
    phase, done = _phase(_view(27.0), ["r0", "r1"], 30.0)
    assert (phase, done) == ("course   27/30 s", False)
    phase, done = _phase(_view(30.5), ["r0", "r1"], 30.0)
    assert (phase, done) == ("course done, convoy settling", True)
    # Robots still moving after the course: not done yet.
    assert _phase(_view(30.5, standing=False), ["r0", "r1"], 30.0)[1] is False


def test_without_a_course_clock_the_time_since_the_leader_moved_counts() -> None:
    assert _phase(_view(None), ["r0", "r1"], 30.0) == ("course done, convoy settling", True)
    assert _phase(_view(None), ["r0", "r1"], 45.0) == ("course   39/45 s", False)
