"""Which robots of a fleet are on the bus: their liveliness tokens, robot by robot.

Every robot declares a token on its ``alive`` key; the wildcard over those keys also matches
the fleet-level tokens (``world/alive``, ``offboard/alive``), which are not robots. The agent
(its view of the column) and the topology manager (a lost robot is an unplanned leave) both
watch robots this way.
"""

from __future__ import annotations

from collections.abc import Callable

from convoy_runtime.engine.bus import Bus, Subscription
from protocols.keys import robot_of, robot_wildcard

__all__ = ["watch_robots"]


def watch_robots(bus: Bus, fleet: str, callback: Callable[[str, bool], None]) -> Subscription:
    """Call ``callback(robot, alive)`` as the fleet's robots' tokens appear and go (the ones
    already present at once); the fleet-level tokens under the same wildcard are passed over.
    """

    def on_token(key: str, alive: bool) -> None:
        robot = robot_of(key)
        if robot is not None:
            callback(robot, alive)

    return bus.watch_presence(robot_wildcard(fleet, "alive"), on_token)
