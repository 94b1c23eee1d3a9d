"""The agent's own streams: the pose history a late-joining follower queries."""

from __future__ import annotations

import gc
import time
import tracemalloc

from convoy_runtime.engine.bus import MemoryBus, MemoryNetwork, Received
from convoy_runtime.engine.config import AgentSettings
from protocols.keys import robot_key
from protocols.messages import PathReference, Pose2D, PoseEstimate, Twist2D
from robots.agent_reports import Reports
from robots.arduino import WheelOdometry
from tests.conftest import wait_until


def _publish(reports: Reports, k: int, *, with_reference: bool) -> None:
    ref = PathReference(pose=Pose2D(x_m=0.5 + k, y_m=-0.25, yaw_rad=0.001 * k),
                        twist=Twist2D(v_mps=0.2, omega_radps=-0.05)) if with_reference else None
    reports.pose(Pose2D(x_m=0.1 * k, y_m=1.0, yaw_rad=-0.2), Twist2D(v_mps=0.15, omega_radps=0.01),
                 WheelOdometry(left_m=0.003 * k, right_m=0.0031 * k), k,
                 stamp_ns=time.time_ns(), reference=ref)


def test_the_history_reply_holds_the_poses_as_published() -> None:
    net = MemoryNetwork()
    bus, peer = MemoryBus("r1", net), MemoryBus("r2", net)
    reports = Reports(AgentSettings(robot_id="r1", fleet="lab"))
    reports.open(bus)
    seen: list[PoseEstimate] = []

    def on_pose(rec: Received[PoseEstimate]) -> None:
        seen.append(rec.msg)

    sub = peer.subscribe(robot_key("lab", "r1", "pose"), PoseEstimate, on_pose)
    bus.serve(robot_key("lab", "r1", "history"), reports.history)
    try:
        for k in range(4):
            _publish(reports, k, with_reference=k % 2 == 1)
        assert wait_until(lambda: len(seen) == 4, timeout_s=3.0)
        replies = peer.query(robot_key("lab", "r1", "history") + "?seconds=30", PoseEstimate)
        # On the wire the publisher numbers the samples of its session; the history keeps the
        # tick's number and no session.
        assert replies == [m.model_copy(update={"session": 0, "seq": k})
                           for k, m in enumerate(seen)]
        assert [m.reference is not None for m in replies] == [False, True, False, True]
        assert reports.history("k", {"seconds": "0"}) == []
    finally:
        sub.close()
        bus.close()
        peer.close()


def test_a_published_pose_costs_the_history_well_under_a_kilobyte() -> None:
    """The history holds history_s × pose_rate_hz poses (600 by default): kept as messages,
    each would cost about 4 KB of model objects."""
    bus = MemoryBus("r1", MemoryNetwork())
    reports = Reports(AgentSettings(robot_id="r1", fleet="lab"))
    reports.open(bus)
    _publish(reports, 0, with_reference=True)
    n = 300
    gc.collect()
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        for k in range(n):
            _publish(reports, k, with_reference=True)
        gc.collect()
        per_pose = (tracemalloc.get_traced_memory()[0] - before) / n
    finally:
        tracemalloc.stop()
        bus.close()
    assert per_pose < 1000, f"{per_pose:.0f} bytes of history per pose"
