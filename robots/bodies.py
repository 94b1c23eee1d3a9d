"""Every robot body a follower knows of: the newest broadcast pose of each robot of its fleet.

:class:`FleetBodies` subscribes to the pose key of every robot of the fleet
(``convoy/@v1/<fleet>/*/pose``, :func:`protocols.keys.robot_wildcard`), whatever column it
is in, standing or moving, and hands the follower's collision guard
(:meth:`convoy_runtime.engine.control.SafetyGuard.apply`) one :class:`~convoy_runtime.engine.control.Body`
per robot other than this one, aged on this robot's monotonic clock. The robot is named by
the robot chunk of the key the pose arrived on, not by the message's ``sender`` field.

Ages: the guard moves a pose on along its broadcast motion for at most
``body_extrapolation_s`` (0.5 s) of its age and leaves out poses older than
``body_max_age_s`` (30 s): a robot that falls silent stands where its board stopped it (the
SET_WHEELS ttl), so its last pose stays an obstacle for that long. Robot side: no numpy.

The predecessor's poses arrive on the follower's own subscription as well: :meth:`FleetBodies.exclude`
leaves that robot out of the wildcard (its samples are dropped before they are decoded) and the
follower hands each of its poses over with :meth:`FleetBodies.note`, so every pose is decoded once.
"""

from __future__ import annotations

import math
import threading

from convoy_runtime.engine.bus import Bus, Received, Subscription
from convoy_runtime.engine.control import Body
from protocols.errors import KeySpaceError
from protocols.keys import parse_key, robot_key, robot_wildcard
from protocols.messages import PoseEstimate

__all__ = ["FleetBodies"]


class FleetBodies:
    """The newest pose of every other robot of a fleet, for the collision guard.

    Args:
        bus: the agent's bus.
        fleet: the fleet id.
        robot_id: this robot (its own poses are left out).
        max_age_s: poses older than this are forgotten (s).
    """

    def __init__(self, bus: Bus, fleet: str, robot_id: str, *, max_age_s: float) -> None:
        self._bus = bus
        self._fleet = fleet
        self._robot_id = robot_id
        self._max_age_ns = int(max_age_s * 1e9)
        self._lock = threading.Lock()
        self._latest: dict[str, tuple[float, float, float, float, float, int]] = {}
        self._excluded: str | None = None
        self._sub: Subscription | None = None
        self._subscribe()

    def _subscribe(self) -> None:
        # Its own poses (and the excluded robot's) come back under the wildcard: dropped
        # before they are decoded. The new subscription is declared before the old one goes,
        # so no other robot's pose falls in between.
        skip = [robot_key(self._fleet, self._robot_id, "pose")]
        if self._excluded is not None:
            skip.append(robot_key(self._fleet, self._excluded, "pose"))
        old, self._sub = self._sub, self._bus.subscribe(
            robot_wildcard(self._fleet, "pose"), PoseEstimate, self._on_pose,
            skip_keys=tuple(skip))
        if old is not None:
            old.close()

    def exclude(self, robot: str | None) -> None:
        """Leave ``robot`` out of the fleet-wide subscription (None: nobody but this robot):
        its poses reach :meth:`note` from the subscription that already decodes them."""
        if robot == self._excluded or self._sub is None:
            return
        self._excluded = robot
        self._subscribe()

    def _on_pose(self, rec: Received[PoseEstimate]) -> None:
        try:
            robot = parse_key(rec.key).robot
        except KeySpaceError:
            return
        if robot is None:
            return
        self.note(robot, rec.msg, rec.recv_mono_ns)

    def note(self, robot: str, msg: PoseEstimate, recv_mono_ns: int) -> None:
        """Take ``msg``, received at ``recv_mono_ns`` on the key of ``robot``, as that
        robot's newest pose (this robot's own is left out)."""
        if robot == self._robot_id:
            return
        p, tw = msg.pose, msg.twist
        state = (p.x_m, p.y_m, p.yaw_rad, tw.v_mps, tw.omega_radps)
        if not all(math.isfinite(v) for v in state):
            return
        with self._lock:
            self._latest[robot] = (*state, recv_mono_ns)

    def bodies(self, now_mono_ns: int) -> list[Body]:
        """One :class:`Body` per robot heard from within ``max_age_s``, aged at
        ``now_mono_ns`` (this robot's monotonic clock); older ones are forgotten."""
        out: list[Body] = []
        with self._lock:
            for robot, (x, y, yaw, v, w, t_ns) in list(self._latest.items()):
                age_ns = now_mono_ns - t_ns
                if age_ns > self._max_age_ns:
                    del self._latest[robot]
                    continue
                out.append(Body(x, y, yaw, v, w, max(age_ns, 0) * 1e-9))
        return out

    def close(self) -> None:
        """Undeclare the subscription."""
        if self._sub is not None:
            self._sub.close()
            self._sub = None
