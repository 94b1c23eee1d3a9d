"""What the agent publishes about itself: its pose estimate and odometry, its status, the one
FAULT of a dead loop, and its own pose history for a late-joining follower's query.

Every stamp is this robot's wall clock (:meth:`Reports.stamp_ns`), shifted in tests by
:data:`CLOCK_OFFSET_ENV` to play robots whose clocks disagree.
"""

from __future__ import annotations

import collections
import math
import os
import threading
import time
from typing import TYPE_CHECKING

from convoy_runtime.engine.bus import Bus, Publisher
from convoy_runtime.engine.config import AgentSettings
from protocols.keys import robot_key
from protocols.messages import (
    ConvoyTopology,
    Odometry,
    PathReference,
    Pose2D,
    PoseEstimate,
    RobotState,
    RobotStatus,
    Role,
    Twist2D,
)

if TYPE_CHECKING:
    from robots.arduino import ArduinoLink, WheelOdometry
    from robots.follower import FollowerRole
    from robots.leader import LeaderRole

STATUS_REJECTED_MAX = 128
"""Rejection labels one RobotStatus carries (``RobotStatus.rejected``)."""

_HistoryRow = tuple[int, int, float, float, float, float, float, float, float,
                    tuple[float, float, float, float, float] | None]
"""One published pose: stamp_ns, seq, x, y, yaw, v, ω, the x/y and yaw variances, and the
reference's x, y, yaw, v, ω (None without one)."""

CLOCK_OFFSET_ENV = "CONVOY_TEST_CLOCK_OFFSET_S"
"""Test-only: seconds added to every stamp this agent puts on the bus (its "wall clock").

Simulates robots whose clocks disagree (``docs/safety.md``, clock offset); a follower must
behave the same whatever its predecessor's offset. Unset (0) on real robots."""


def clock_offset_ns_from_env() -> int:
    """The test clock offset of :data:`CLOCK_OFFSET_ENV` in ns (0 when unset or not a number)."""
    try:
        offset_s = float(os.environ.get(CLOCK_OFFSET_ENV, "0") or "0")
    except ValueError:
        return 0
    return int(offset_s * 1e9) if math.isfinite(offset_s) else 0


class Reports:
    """The robot's own streams on the bus. :meth:`open` declares them once the bus is up.

    Args:
        settings: the robot's configuration (its id, fleet, rates, history length).
    """

    def __init__(self, settings: AgentSettings) -> None:
        self._settings = settings
        self.robot_id = settings.robot_id
        self._clock_offset_ns = clock_offset_ns_from_env()
        self._lock = threading.Lock()
        # The poses published, as plain numbers (:data:`_HistoryRow`): a PoseEstimate with its
        # reference is seven model objects, ~4 KB; a row is a tenth of that, and the history
        # holds history_s × pose_rate_hz of them. A query rebuilds the messages.
        self._history: collections.deque[_HistoryRow] = collections.deque(
            maxlen=max(10, int(settings.control.history_s * settings.publish.pose_rate_hz)))
        self._status_seq = 0
        self._bus: Bus | None = None
        self._pose_pubs: tuple[Publisher, Publisher] | None = None

    def key(self, subject: str) -> str:
        """This robot's key for ``subject``."""
        return robot_key(self._settings.fleet, self.robot_id, subject)

    def stamp_ns(self) -> int:
        """This robot's wall clock for message stamps (shifted by the test clock offset)."""
        return time.time_ns() + self._clock_offset_ns

    def open(self, bus: Bus) -> None:
        """Publish on ``bus`` from now on. The pose and odometry publishers are declared once
        here: building and checking both keys on every tick costs more than publishing."""
        self._bus = bus
        self._pose_pubs = (bus.publisher(self.key("pose")), bus.publisher(self.key("odom")))

    def pose(self, pose: Pose2D, twist: Twist2D, odo: WheelOdometry, seq: int, *,
             stamp_ns: int, reference: PathReference | None = None) -> None:
        """Publish this robot's pose estimate (with the follower law's reference for this
        tick, if it ran) and odometry, stamped ``stamp_ns`` (wall ns); keep it for history."""
        assert self._pose_pubs is not None, "Reports.open first"
        # Odometry error grows with distance: 1 % of it as σ, plus a floor.
        dist = abs(odo.left_m) + abs(odo.right_m)
        var_xy = (0.005 + 0.005 * dist) ** 2
        var_yaw = (0.01 + 0.01 * dist) ** 2
        msg = PoseEstimate(
            pose=pose, twist=twist, seq=seq, sender=self.robot_id, stamp_ns=stamp_ns,
            covariance=(var_xy, 0.0, 0.0, 0.0, var_xy, 0.0, 0.0, 0.0, var_yaw),
            reference=reference,
        )
        pose_pub, odom_pub = self._pose_pubs
        pose_pub.put(msg)
        odom_pub.put(Odometry(
            pose=Pose2D(x_m=odo.x_m, y_m=odo.y_m, yaw_rad=odo.yaw_rad), twist=twist,
            left_m=odo.left_m, right_m=odo.right_m, seq=seq, sender=self.robot_id,
            stamp_ns=msg.stamp_ns,
        ))
        ref = None if reference is None else (
            reference.pose.x_m, reference.pose.y_m, reference.pose.yaw_rad,
            reference.twist.v_mps, reference.twist.omega_radps)
        with self._lock:
            self._history.append((stamp_ns, seq, pose.x_m, pose.y_m, pose.yaw_rad, twist.v_mps,
                                  twist.omega_radps, var_xy, var_yaw, ref))

    def history(self, key: str, params: dict[str, str]) -> list[tuple[str, PoseEstimate]]:
        """The reply to a history query: this robot's poses of the last ``seconds`` (30)."""
        try:
            seconds = float(params.get("seconds", "30"))
        except ValueError:
            seconds = 30.0
        cutoff = self.stamp_ns() - int(seconds * 1e9)
        with self._lock:
            rows = [row for row in self._history if row[0] >= cutoff]
        return [(key, self._history_message(row)) for row in rows]

    def _history_message(self, row: _HistoryRow) -> PoseEstimate:
        """The PoseEstimate :meth:`pose` published for ``row`` (the same fields, so the
        same bytes on the wire)."""
        stamp_ns, seq, x, y, yaw, v, w, var_xy, var_yaw, ref = row
        reference = None if ref is None else PathReference(
            pose=Pose2D(x_m=ref[0], y_m=ref[1], yaw_rad=ref[2]),
            twist=Twist2D(v_mps=ref[3], omega_radps=ref[4]))
        return PoseEstimate(
            pose=Pose2D(x_m=x, y_m=y, yaw_rad=yaw), twist=Twist2D(v_mps=v, omega_radps=w),
            seq=seq, sender=self.robot_id, stamp_ns=stamp_ns,
            covariance=(var_xy, 0.0, 0.0, 0.0, var_xy, 0.0, 0.0, 0.0, var_yaw),
            reference=reference,
        )

    def status(self, now_mono_ns: int, pose: Pose2D, twist: Twist2D, *, role: Role,
               state: RobotState, topology: ConvoyTopology | None, faults: tuple[str, ...],
               recoveries: int, link: ArduinoLink, leader: LeaderRole,
               follower: FollowerRole) -> None:
        """Publish RobotStatus with the ``pose`` and ``twist`` of the tick just run."""
        assert self._bus is not None, "Reports.open first"
        st = link.status
        ages: dict[str, float] = {}
        if st.last_telemetry_age_s is not None:
            ages["arduino"] = round(st.last_telemetry_age_s, 3)
        leading = role is Role.LEADER
        if not leading:
            age = follower.predecessor_age_s(now_mono_ns)
            if math.isfinite(age):
                ages["predecessor"] = round(age, 3)
        else:
            cmd_age = leader.command_age_s(now_mono_ns)
            if cmd_age is not None and math.isfinite(cmd_age):
                ages["cmd"] = round(cmd_age, 3)
        rejected = {f"bus:{k}": v for k, v in self._bus.stats.snapshot().items()}
        for reason, count in link.stats.rejected.items():
            rejected[f"serial:{reason}"] = count
        if len(rejected) > STATUS_REJECTED_MAX:
            # The status holds so many labels (one per subject, reason and field): the largest
            # counts by name, the rest together.
            ranked = sorted(rejected.items(), key=lambda kv: kv[1], reverse=True)
            rejected = dict(ranked[:STATUS_REJECTED_MAX - 1])
            rejected["other"] = sum(count for _, count in ranked[STATUS_REJECTED_MAX - 1:])
        found = topology.locate(self.robot_id) if topology is not None else None
        gap = None if leading else follower.gap_m
        self._status_seq += 1
        self._bus.publish(self.key("status"), RobotStatus(
            robot_id=self.robot_id, role=role, state=state,
            index=found[1] if found else -1,
            predecessor=None if leading else follower.predecessor,
            convoy_id=found[0].convoy_id if found else "",
            topology_version=topology.version if topology else 0,
            faults=faults, link_ages_s=ages, rejected=rejected, pose=pose,
            v_mps=twist.v_mps, gap_m=gap if gap is not None and math.isfinite(gap) else None,
            controller="" if leading else self._settings.control.controller,
            recoveries=recoveries,
            course_s=leader.course_time_s if leading else None,
            seq=self._status_seq % 2**32, sender=self.robot_id, stamp_ns=self.stamp_ns(),
        ))

    def fault(self, bus: Bus, role: Role, where: str, exc: BaseException) -> None:
        """Publish the one FAULT status of a dead loop: ``crashed:<type>``, ``in:<where>``."""
        bus.publish(self.key("status"), RobotStatus(
            robot_id=self.robot_id, role=role, state=RobotState.FAULT,
            faults=(f"crashed:{type(exc).__name__}", f"in:{where}"[:200]),
            seq=(self._status_seq + 1) % 2**32, sender=self.robot_id,
            stamp_ns=self.stamp_ns()))
