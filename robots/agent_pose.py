"""Where the robot stands: its start pose, the operator's pose order, the map-frame pose.

The robot's map-frame pose is ``correction ∘ start ∘ odometry``: ``start`` is where the
odometry's origin lies in the map (the configured initial pose, a pose resumed from the
store, or the operator's order), ``correction`` the map → odom correction of the mapper.
A robot whose start is unknown (``pose:unknown``) stays READY and publishes no pose
(``docs/safety.md``, a restarted agent; ``robots/pose_store.py``).
"""

from __future__ import annotations

import logging
import threading
import time
from typing import TYPE_CHECKING

from convoy_runtime.engine.config import AgentSettings
from protocols.geometry import compose, inverse, wrap_angle
from protocols.messages import Pose2D
from robots.pose_store import (
    MOVED_M,
    PREDICTED_GAP_MARGIN_M,
    PoseStore,
    StartDecision,
    StartKind,
    UnreadableStore,
    decide_start,
)

if TYPE_CHECKING:
    from robots.arduino import WheelOdometry

log = logging.getLogger("convoy.agent")

RESUMED_GAP_MARGIN_M = PREDICTED_GAP_MARGIN_M
"""A robot resumed from a pose stored by a process that ended unannounced (a SIGKILL: its
coast is a prediction) keeps this much more gap to the robot ahead, and reports
:data:`~robots.pose_store.POSE_PREDICTED` so that the robot behind keeps as much more to it,
until an operator sets its pose: the prediction may be off by as much (``docs/safety.md``, a
restarted agent)."""

POSE_UNKNOWN = "pose:unknown"
"""The fault of a robot that does not know where it stands: it stays READY, publishes no pose,
and waits for ``convoy pose`` (``docs/safety.md``, a restarted agent)."""


class RobotPose:
    """The start of the robot's odometry in the map, how it was set, and its pose store.

    Thread-safe: the control loop reads it, the operator's order (a bus thread) sets it.

    Args:
        settings: the robot's configuration (``initial_pose``, ``[state]``).
    """

    def __init__(self, settings: AgentSettings) -> None:
        self._settings = settings
        self._lock = threading.Lock()
        ip = settings.initial_pose
        self._start: Pose2D | None = Pose2D(x_m=ip.x_m, y_m=ip.y_m, yaw_rad=ip.yaw_rad)
        """The map-frame pose of the odometry's origin (None: unknown, ``pose:unknown``)."""
        self._moved_base_m = 0.0
        """Wheel travel of the odometry when the pose was last set (``moved`` counts from it)."""
        self._resumed_moved = False
        """The pose was resumed from a robot that had moved: it stays "moved" (only a pose an
        operator or the configuration set makes a standing robot's stored pose trusted)."""
        self.gap_margin_m = 0.0
        """Extra gap kept for an uncertain resumed pose (:data:`RESUMED_GAP_MARGIN_M`)."""
        self.store: PoseStore | None = None
        self.decision: StartDecision | None = None

    def decide_start(self) -> None:
        """Where this robot starts from: the configured pose, its stored last pose, or
        nowhere (``robots/pose_store.py``); with ``[state] dir`` unset, the configured pose."""
        state = self._settings.state
        if state.dir is None:
            return
        robot_id = self._settings.robot_id
        store = PoseStore(state.dir / f"{robot_id}.pose.json")
        ip = self._settings.initial_pose
        try:
            stored, unreadable = store.load(), ""
        except UnreadableStore as exc:
            stored, unreadable = None, str(exc)
        decision = decide_start(stored, configured=(ip.x_m, ip.y_m, ip.yaw_rad),
                                now_ns=time.time_ns(), boot=store.boot,
                                resume_window_s=state.resume_window_s, unreadable=unreadable)
        self.decision = decision
        self.store = store
        if decision.pose is None:
            self._start = None
            log.warning("pose unknown: %s; the robot stays READY until an operator sets its "
                        "pose (convoy pose %s --xy X,Y --yaw YAW)", decision.reason, robot_id)
        else:
            x, y, yaw = decision.pose
            self._start = Pose2D(x_m=x, y_m=y, yaw_rad=wrap_angle(yaw))
            log.log(logging.WARNING if decision.kind is StartKind.RESUMED else logging.INFO,
                    "start pose (%.3f, %.3f, %.3f): %s", x, y, yaw, decision.reason)
            self._resumed_moved = decision.kind is StartKind.RESUMED
            if self._resumed_moved and stored is not None and stored.coast_s > 0.0:
                self.gap_margin_m = RESUMED_GAP_MARGIN_M
                log.warning("the last pose was stored while driving (the process ended "
                            "unannounced): keeping %.2f m more gap until an operator sets the "
                            "pose", RESUMED_GAP_MARGIN_M)
            # The file says at once where this robot stands.
            store.save(x, y, yaw, moved=self._resumed_moved)
        store.start()

    def in_map(self, odo: WheelOdometry, correction: Pose2D) -> Pose2D:
        """The map-frame pose at odometry ``odo`` (with the start unknown, the odometry's own
        pose, which is never published)."""
        with self._lock:
            start = self._start or Pose2D()
        x, y, yaw = compose((correction.x_m, correction.y_m, correction.yaw_rad),
                            compose((start.x_m, start.y_m, start.yaw_rad),
                                    (odo.x_m, odo.y_m, odo.yaw_rad)))
        return Pose2D(x_m=x, y_m=y, yaw_rad=yaw)

    def known_and_moved(self, odo: WheelOdometry) -> tuple[bool, bool]:
        """Whether the start is known, and whether the robot moved since its pose was set
        (the store trusts the pose of a robot that did not)."""
        with self._lock:
            return self._start is not None, self._resumed_moved or (
                abs(odo.left_m) + abs(odo.right_m) - self._moved_base_m > MOVED_M)

    def set(self, given: Pose2D, odo: WheelOdometry, correction: Pose2D) -> None:
        """From now on the robot stands at ``given`` (the operator's order), its odometry at
        ``odo`` and the correction ``correction``: the pose is trusted, the margin dropped."""
        # correction ∘ start ∘ odo = given, so start = correction⁻¹ ∘ given ∘ odo⁻¹.
        x, y, yaw = compose(inverse((correction.x_m, correction.y_m, correction.yaw_rad)),
                            compose((given.x_m, given.y_m, given.yaw_rad),
                                    inverse((odo.x_m, odo.y_m, odo.yaw_rad))))
        with self._lock:
            self._start = Pose2D(x_m=x, y_m=y, yaw_rad=yaw)
            self._moved_base_m = abs(odo.left_m) + abs(odo.right_m)
            self._resumed_moved = False
            self.gap_margin_m = 0.0
        if self.store is not None:
            self.store.save(given.x_m, given.y_m, given.yaw_rad, moved=False)

    def offer(self, pose: Pose2D, *, moved: bool, v_mps: float = 0.0, omega_radps: float = 0.0,
              coast_s: float = 0.0) -> None:
        """Hand ``pose`` to the store (if there is one), with the command the board drives on
        with should the process die now."""
        if self.store is not None:
            self.store.offer(pose.x_m, pose.y_m, pose.yaw_rad, moved=moved, v_mps=v_mps,
                             omega_radps=omega_radps, coast_s=coast_s)

    def close(self) -> None:
        """Stop the store's writer (after its last pose is written)."""
        if self.store is not None:
            self.store.stop()
