"""watch_robots: the fleet's robots' liveliness, robot by robot, fleet-level tokens passed over."""

from __future__ import annotations

from convoy_runtime.engine.bus.memory import MemoryBus, MemoryNetwork
from convoy_runtime.engine.presence import watch_robots
from protocols.keys import fleet_key, robot_key


def test_robots_come_and_go_and_fleet_tokens_are_passed_over() -> None:
    net = MemoryNetwork()
    seen: list[tuple[str, bool]] = []
    early = MemoryBus("r1", net).declare_token(robot_key("lab", "r1", "alive"))
    MemoryBus("offboard", net).declare_token(fleet_key("lab", "offboard/alive"))
    MemoryBus("world", net).declare_token(fleet_key("lab", "world/alive"))
    MemoryBus("x9", net).declare_token(robot_key("other", "x9", "alive"))

    sub = watch_robots(MemoryBus("watcher", net), "lab", lambda r, a: seen.append((r, a)))
    assert seen == [("r1", True)]  # the ones already present, at once

    late = MemoryBus("r2", net).declare_token(robot_key("lab", "r2", "alive"))
    early.close()
    assert seen[1:] == [("r2", True), ("r1", False)]

    sub.close()
    late.close()
    assert len(seen) == 3
