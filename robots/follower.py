"""The follower's side of the agent: its predecessor's stream and history on the bus.

:class:`FollowerRole` is owned by :class:`robots.agent.Agent`. It subscribes to the pose of the
robot the topology names as its predecessor, feeds that robot's history (backfilled from its
``history`` queryable when it (re)targets) to the follower's decision,
:class:`convoy_runtime.engine.follower.FollowerCore`, maps its own clock onto the predecessor's
time line (:class:`convoy_runtime.engine.clock.ClockMap`) and steps the core each tick with
every other robot of the fleet as a body (:class:`robots.bodies.FleetBodies`). The lockstep
benchmarks step the same core on simulated time.

Topology changes (``docs/topology.md``) reach it through :meth:`FollowerRole.apply_topology`;
what a JOINING, re-targeted or LEAVING robot does is the core's; this shell publishes the
SETTLED report the core asks for. Robot side: no numpy.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from pydantic import ValidationError

from convoy_runtime.engine.bus import Bus, Received, Subscription
from convoy_runtime.engine.clock import ClockMap
from convoy_runtime.engine.config import AgentSettings
from convoy_runtime.engine.control import PathPoint
from convoy_runtime.engine.errors import ConvoyError
from convoy_runtime.engine.follower import ControllerSpec, FollowerCore, FollowerTick
from protocols.keys import robot_key
from protocols.messages import (
    ConvoyTopology,
    PathReference,
    Pose2D,
    PoseEstimate,
    RobotStatus,
    TopologyMode,
    TopologyOp,
    TopologyRequest,
    Twist2D,
)
from robots.bodies import FleetBodies
from robots.pose_store import POSE_PREDICTED, PREDICTED_GAP_MARGIN_M

log = logging.getLogger("convoy.follower")


class FollowerRole:
    """Tracks one predecessor (which one can change at any time: :meth:`retarget`).

    Args:
        settings: the robot's configuration (control, geometry, safety sections are used).
        bus: the agent's bus.
        on_pose: called (from the transport thread) after each accepted predecessor pose with
            (pose stamp wall ns, arrival wall ns); the agent wakes its loop on it.
    """

    def __init__(self, settings: AgentSettings, bus: Bus,
                 on_pose: Callable[[int, int], None]) -> None:
        self.settings = settings
        self._bus = bus
        self._on_pose = on_pose
        # The transport thread adds samples while the control loop steps: one lock for both.
        self._lock = threading.Lock()
        self.predecessor: str | None = None
        self._sub: Subscription | None = None
        self._status_sub: Subscription | None = None
        self._predecessor_margin_m = 0.0
        """Extra gap kept to a predecessor whose pose is a prediction (its status reports
        :data:`~robots.pose_store.POSE_PREDICTED`)."""
        self._clock = ClockMap()
        self._last_mono_ns: int | None = None
        self._retarget_mono_ns: int | None = None
        self._had_target = False
        self.core = FollowerCore(ControllerSpec.from_settings(settings))
        """The follower's decision, stepped each :meth:`command`."""
        # Every robot of the fleet, for the guard against collisions with any body.
        self._bodies = FleetBodies(bus, settings.fleet, settings.robot_id,
                                   max_age_s=self.core.controller.guard.limits.body_max_age_s)
        self.gap_m: float | None = None
        """Body-to-body distance to the predecessor at the last tick (None: unknown)."""
        self._refused = 0
        self._refusing = False
        self._reference: PathReference | None = None
        # The law's point of the last command, made a message when first asked for: the agent
        # asks after the tick's SET_WHEELS, so building it never delays the wheels.
        self._point: PathPoint | None = None
        self._point_pending = False

    @property
    def reference(self) -> PathReference | None:
        """The point of the path the law steered to at the last :meth:`command` (None: the
        law did not run, or the point is no valid message), which the agent broadcasts with
        this robot's pose."""
        if self._point_pending:
            self._point_pending = False
            self._reference = self._hand_down(self._point)
        return self._reference

    @property
    def refused_references(self) -> int:
        """Path points not handed down because they were no valid message."""
        _ = self.reference
        return self._refused

    @property
    def mode(self) -> TopologyMode | None:
        """This robot's state in the topology (None: no topology, or in no column)."""
        return self.core.mode

    # -- predecessor ------------------------------------------------------------------------

    def apply_topology(self, topo: ConvoyTopology, *, follows: bool = True) -> None:
        """Take this robot's target, mode and manoeuvre from a (newer) topology.

        ``follows`` False: the robot leads (or is in no column) and tracks nobody.
        """
        with self._lock:
            target = self.core.apply_topology(topo, self.settings.robot_id)
        self.retarget(target if follows else None)

    def retarget(self, predecessor: str | None) -> None:
        """Follow ``predecessor`` from now on (None: nobody; the robot stays stopped)."""
        if predecessor == self.predecessor:
            return
        log.info("following %s", predecessor or "nobody")
        for sub in (self._sub, self._status_sub):
            if sub is not None:
                sub.close()
        self._sub = self._status_sub = None
        with self._lock:
            self._predecessor_margin_m = 0.0
            # A switch from one stream to another is not a loss of data: the new
            # predecessor's age counts from the switch until its first pose arrives. (To
            # nobody, too: a robot promoted to leader must not latch HOLD in the instant
            # before its role changes; one left out of every column holds 1.5 s later.)
            switch = self._had_target
            self._had_target = self._had_target or predecessor is not None
            self.predecessor = predecessor
            self._clock.reset()
            self._last_mono_ns = None
            self._retarget_mono_ns = time.monotonic_ns() if switch else None
            self.core.retarget(predecessor)
        if predecessor is None:
            self._bodies.exclude(None)
            return
        self._sub = self._bus.subscribe(
            robot_key(self.settings.fleet, predecessor, "pose"), PoseEstimate, self._on_pred_pose
        )
        self._status_sub = self._bus.subscribe(
            robot_key(self.settings.fleet, predecessor, "status"), RobotStatus,
            self._on_pred_status)
        self._bodies.exclude(predecessor)
        threading.Thread(target=self._backfill, args=(predecessor,), name="backfill",
                         daemon=True).start()

    def _backfill(self, predecessor: str) -> None:
        """Join late: fill the history from the predecessor's queryable."""
        # All the history the law keeps: a robot far behind its new predecessor (a merge)
        # finds the point of that robot's path nearest to it only if the path reaches back.
        control = self.settings.control
        seconds = max(control.delay_s * 3 + 5, control.history_s)
        selector = robot_key(self.settings.fleet, predecessor, "history") + f"?seconds={seconds:.1f}"
        try:
            samples = self._bus.query(selector, PoseEstimate, timeout_s=2.0)
        except ConvoyError as exc:
            log.warning("history query to %s failed: %s", predecessor, exc)
            with self._lock:
                # Measure on the live poses alone (a joiner then waits for the path to come by).
                if self.predecessor == predecessor:
                    self.core.backfilled = True
            return
        with self._lock:
            if self.predecessor != predecessor:
                return
            # Newest first: each older sample then lands at the history's oldest end, where
            # an insert is cheap (oldest first, each insert rebuilds every newer sample's
            # cumulative values while the control loop waits on this lock).
            for msg in sorted(samples, key=lambda m: m.stamp_ns, reverse=True):
                self._add(msg)
            self.core.backfilled = True
        log.info("history of %s: %d samples", predecessor, len(samples))

    def _add(self, msg: PoseEstimate) -> None:
        p, tw, r = msg.pose, msg.twist, msg.reference
        point = None if r is None else PathPoint(r.pose.x_m, r.pose.y_m, r.pose.yaw_rad,
                                                 r.twist.v_mps, r.twist.omega_radps)
        self.core.add(msg.stamp_ns * 1e-9, p.x_m, p.y_m, p.yaw_rad, tw.v_mps, tw.omega_radps,
                      point)

    def _on_pred_pose(self, rec: Received[PoseEstimate]) -> None:
        msg = rec.msg
        with self._lock:
            if msg.sender and msg.sender != self.predecessor:
                return
            self._clock.observe(msg.stamp_ns, rec.recv_mono_ns)
            self._last_mono_ns = rec.recv_mono_ns
            self._add(msg)
            robot = self.predecessor
        # A body for the guard too (the fleet-wide subscription leaves this robot out).
        if robot is not None:
            self._bodies.note(robot, msg, rec.recv_mono_ns)
        self._on_pose(msg.stamp_ns, rec.recv_ns)

    def _on_pred_status(self, rec: Received[RobotStatus]) -> None:
        msg = rec.msg
        with self._lock:
            if msg.robot_id != self.predecessor:
                return
            self._predecessor_margin_m = (PREDICTED_GAP_MARGIN_M if POSE_PREDICTED in msg.faults
                                          else 0.0)

    def predecessor_age_s(self, now_mono_ns: int) -> float:
        """Age of the newest predecessor pose on this robot's clock (s). After a switch of
        predecessor (or to none) and before its first pose, the time since the switch; inf
        before the first predecessor ever sent a pose."""
        with self._lock:
            last = self._last_mono_ns if self._last_mono_ns is not None else (
                self._retarget_mono_ns)
            if last is None:
                return float("inf")
            return (now_mono_ns - last) * 1e-9

    def reset_guard(self, v_mps: float = 0.0, omega_radps: float = 0.0) -> None:
        """Restart the guard's rate limits from this command (after a stop or a resume)."""
        with self._lock:
            self.core.reset_guard(v_mps, omega_radps)

    # -- control ----------------------------------------------------------------------------

    def command(self, pose: Pose2D, twist: Twist2D, *, extra_gap_m: float,
                now_mono_ns: int) -> tuple[float, float]:
        """The guarded (v, ω) for this tick (:meth:`FollowerCore.step`). Without predecessor
        data yet, or while waiting for a new predecessor's path to come by, the last command
        ramped down to a stop."""
        bodies = self._bodies.bodies(now_mono_ns)
        with self._lock:
            t_pred = self._clock.to_remote_s(now_mono_ns)
            # A predecessor whose pose is a prediction may be nearer than it says.
            out = self.core.step(FollowerTick(
                pose.x_m, pose.y_m, pose.yaw_rad, twist.v_mps, twist.omega_radps,
                now_s=now_mono_ns * 1e-9, t_s=t_pred, bodies=bodies,
                extra_gap_m=extra_gap_m + self._predecessor_margin_m))
            version = self.core.topology_version
            mode = self.core.mode
        self.gap_m = None if out.gap_m is None else (
            out.gap_m - 2.0 * self.settings.geometry.radius_m)
        self._point, self._point_pending = out.reference, True
        if out.settled and mode is not None:
            rid = self.settings.robot_id
            self._bus.publish(robot_key(self.settings.fleet, rid, "settled"), TopologyRequest(
                op=TopologyOp.SETTLED, robot=rid, version=version, sender=rid))
            log.info("%s settled (topology v%d)", mode.value, version)
        return out.v_mps, out.omega_radps

    def _hand_down(self, ref: PathPoint | None) -> PathReference | None:
        """The law's path point as the message the robot behind gets; None when it is not a
        valid one (a yaw rate past the wire's bound, read off a sharp bend of the path): the
        robot behind then tracks this robot's pose for that tick."""
        if ref is None:
            return None
        try:
            out = PathReference(
                pose=Pose2D(x_m=ref.x_m, y_m=ref.y_m, yaw_rad=ref.yaw_rad),
                twist=Twist2D(v_mps=ref.v_mps, omega_radps=ref.omega_radps))
        except ValidationError as exc:
            self._refused += 1
            if not self._refusing:
                log.warning("path point not handed down (out of the message's range): %s",
                            "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}"
                                      for e in exc.errors()))
            self._refusing = True
            return None
        self._refusing = False
        return out

    def close(self) -> None:
        """Undeclare the predecessor and fleet pose subscriptions."""
        for sub in (self._sub, self._status_sub):
            if sub is not None:
                sub.close()
        self._sub = self._status_sub = None
        self._bodies.close()
