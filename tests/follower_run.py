"""A follower's bus shell on a memory network, behind a predecessor with a history.

Not a test module: :func:`follower_behind` gives r2's :class:`robots.follower.FollowerRole`
following r1, which has driven along x for the last 4 s (a 20 Hz stream) and stands where
the test says, for tests that step the role as the agent does.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager

from convoy_runtime.engine.bus import MemoryBus, MemoryNetwork
from convoy_runtime.engine.config import AgentSettings
from protocols.keys import robot_key
from protocols.messages import Pose2D, PoseEstimate, Twist2D
from robots.follower import FollowerRole
from tests.conftest import wait_until

PERIOD_NS = 50_000_000
"""r1's pose stream: 20 Hz."""


@contextmanager
def follower_behind(*, ahead_m: float, v_mps: float) -> Iterator[tuple[FollowerRole, MemoryBus]]:
    """Yield (r2's role, r1's bus) once r2 has heard r1, which drove the last 4 s at
    ``v_mps`` along x and now stands ``ahead_m`` (centre to centre) in front of r2 at the
    origin. Everything is closed after."""
    net = MemoryNetwork()
    bus, r1 = MemoryBus("r2", net), MemoryBus("r1", net)
    role = FollowerRole(AgentSettings(robot_id="r2", fleet="lab", role="follower"), bus,
                        lambda stamp, arrival: None)
    try:
        role.retarget("r1")
        now_ns = time.time_ns()
        for k in range(80, -1, -1):
            r1.publish(robot_key("lab", "r1", "pose"), PoseEstimate(
                stamp_ns=now_ns - k * PERIOD_NS, sender="r1",
                pose=Pose2D(x_m=ahead_m - v_mps * k * PERIOD_NS * 1e-9),
                twist=Twist2D(v_mps=v_mps)))
        assert wait_until(lambda: role.predecessor_age_s(time.monotonic_ns()) < 1.0,
                          timeout_s=5.0), "r2 never heard r1"
        yield role, r1
    finally:
        role.close()
        r1.close()
        bus.close()


def speed_after_two_ticks(role: FollowerRole, v_mps: float) -> float:
    """The role's speed two ticks (0.1 s) after its guard restarts from ``v_mps``, at the
    origin heading along x."""
    role.reset_guard(v_mps)
    me, tw = Pose2D(), Twist2D(v_mps=v_mps)
    role.command(me, tw, extra_gap_m=0.0, now_mono_ns=time.monotonic_ns())
    v, _ = role.command(me, tw, extra_gap_m=0.0, now_mono_ns=time.monotonic_ns() + 10**8)
    return v
