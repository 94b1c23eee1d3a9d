"""The follower's side of the agent: its predecessor's stream, history and control law.

:class:`FollowerRole` is owned by :class:`robots.agent.Agent`. It subscribes to the pose of the
robot the topology names as its predecessor, keeps that robot's history (backfilled from its
``history`` queryable when it (re)targets), maps its own clock onto the predecessor's time line
(:class:`convoy_runtime.engine.clock.ClockMap`) and, each tick, asks the configured control law for a
guarded command; the guard also keeps clear of every other robot of the fleet
(:class:`robots.bodies.FleetBodies`).

Topology changes (``docs/topology.md``) reach it through :meth:`FollowerRole.apply_topology`:
a robot JOINING drives onto its predecessor's path from where it stands (its lateral offset
and time gap move at bounded rates, :class:`convoy_runtime.engine.manoeuvre.Manoeuvre`), a robot whose
predecessor changes closes (or opens) the time gap the same way, a robot LEAVING pulls out to
the offset the topology gives and stops; the JOINING or LEAVING robot reports SETTLED to the
authority when its manoeuvre is done. Robot side: no numpy.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any

from convoy_runtime.engine.bus import Bus, Received, Subscription
from convoy_runtime.engine.clock import ClockMap
from convoy_runtime.engine.config import AgentSettings
from convoy_runtime.engine.control import FollowerInputs, PathPoint
from convoy_runtime.engine.errors import ConvoyError
from convoy_runtime.engine.manoeuvre import (
    Manoeuvre,
    join_ready,
    nearest_on_path,
    pull_out_wait_s,
    shifted_pose,
)
from protocols.keys import robot_key
from protocols.messages import (
    ConvoyTopology,
    PathReference,
    Pose2D,
    PoseEstimate,
    TopologyMode,
    TopologyOp,
    TopologyRequest,
    Twist2D,
)
from robots.bodies import FleetBodies

SETTLED_REPEAT_S = 2.0
"""A SETTLED report is repeated this often until the topology's mode changes (s)."""
REMEASURE_S = 0.5
"""A follower waiting for its new predecessor's path to come by measures again this often (s)."""
PULL_OUT_TIMEOUT_S = 5.0
"""A leaver that has not reached its offset this long after tracking it brakes anyway (s)."""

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
        self.s = settings
        self._bus = bus
        self._on_pose = on_pose
        self._lock = threading.Lock()
        self.predecessor: str | None = None
        self._sub: Subscription | None = None
        self._clock = ClockMap()
        self._last_mono_ns: int | None = None
        self._latest: PoseEstimate | None = None
        self._controller = self._make_controller()
        # Every robot of the fleet, for the guard against collisions with any body.
        self._bodies = FleetBodies(bus, settings.fleet, settings.robot_id,
                                   max_age_s=self._controller.guard.limits.body_max_age_s)
        self.gap_m: float | None = None
        """Body-to-body distance to the predecessor at the last tick (None: unknown)."""
        self.reference: PathReference | None = None
        """The point of the path the law steered to at the last :meth:`command` (None: the
        law did not run), which the agent broadcasts with this robot's pose."""
        self.manoeuvre = Manoeuvre(delay_s=settings.control.delay_s)
        self.mode: TopologyMode | None = None
        """This robot's state in the topology (None: no topology, or in no column)."""
        self._had_target = False
        self._measure = False
        self._topology_version = 0
        self._settled_sent_mono_ns: int | None = None
        self._last_cmd_mono_ns: int | None = None
        self._stop_v_mps: float | None = None
        self._wait_s = 0.0
        self._retarget_mono_ns: int | None = None
        self._fresh_guard = False
        self._backfilled = False
        self._waiting = False
        self._next_measure_mono_ns = 0
        self._in_place_s = 0.0

    def _make_controller(self) -> Any:
        from convoy_runtime.engine.control import make_controller

        c, g = self.s.control, self.s.geometry
        params: dict[str, Any] = {
            # The guard works centre to centre; the config's safety distance is body to body.
            "delay_s": c.delay_s,
            "safety_distance_m": c.safety_distance_m + 2.0 * g.radius_m,
            "v_max_mps": g.max_v_mps,
            "omega_max_radps": g.max_omega_radps,
            "a_max_mps2": g.max_accel_mps2,
            "alpha_max_radps2": g.max_alpha_radps2,
            "stale_after_s": self.s.safety.predecessor_hold_s,
            "max_duration_s": c.history_s,
            "follows": c.follows,
        }
        if c.controller == "paper":
            params.update(k1=c.k1, k2=c.k2)
        return make_controller(c.controller, **params)

    # -- predecessor ------------------------------------------------------------------------

    def apply_topology(self, topo: ConvoyTopology, *, follows: bool = True) -> None:
        """Take this robot's target, mode and manoeuvre from a (newer) topology.

        ``follows`` False: the robot leads (or is in no column) and tracks nobody.
        """
        target, skipped = topo.target_of(self.s.robot_id)
        mode = topo.mode_of(self.s.robot_id)
        with self._lock:
            joining_now = mode is TopologyMode.JOINING and self.mode is not TopologyMode.JOINING
            self.mode = mode
            self._topology_version = topo.version
            self._settled_sent_mono_ns = None
            leaving = mode is TopologyMode.LEAVING
            self.manoeuvre.aim(gaps=skipped + 1,
                               offset_m=topo.pull_out_m.get(self.s.robot_id, 0.0) if leaving
                               else 0.0, stop=leaving)
            if not leaving:
                self._stop_v_mps = None
            if joining_now:
                self._measure = True
                self._next_measure_mono_ns = 0
            self._wait_s = pull_out_wait_s(topo, self.s.robot_id, self.manoeuvre.limits)
        self.retarget(target if follows else None)

    def retarget(self, predecessor: str | None) -> None:
        """Follow ``predecessor`` from now on (None: nobody; the robot stays stopped)."""
        if predecessor == self.predecessor:
            return
        log.info("following %s", predecessor or "nobody")
        if self._sub is not None:
            self._sub.close()
            self._sub = None
        with self._lock:
            # The first predecessor is taken at the configured gap (the column is formed at
            # start); a later one at the gap the robot really has to it, closed smoothly.
            # A switch from one stream to another is not a loss of data: the new
            # predecessor's age counts from the switch until its first pose arrives. (To
            # nobody, too: a robot promoted to leader must not latch HOLD in the instant
            # before its role changes; one left out of every column holds 1.5 s later.)
            switch = self._had_target
            if predecessor is not None:
                self._measure = self._measure or self._had_target
                self._had_target = True
            self.predecessor = predecessor
            self._clock.reset()
            self._last_mono_ns = None
            self._retarget_mono_ns = time.monotonic_ns() if switch else None
            self._latest = None
            self._controller = self._make_controller()
            # The new guard's rate limits start from the robot's speed at its first step.
            self._fresh_guard = True
            self._backfilled = False
            self._waiting = False
            self._next_measure_mono_ns = 0
        if predecessor is None:
            return
        self._sub = self._bus.subscribe(
            robot_key(self.s.fleet, predecessor, "pose"), PoseEstimate, self._on_pred_pose
        )
        threading.Thread(target=self._backfill, args=(predecessor,), name="backfill",
                         daemon=True).start()

    def _backfill(self, predecessor: str) -> None:
        """Join late: fill the history from the predecessor's queryable."""
        # All the history the law keeps: a robot far behind its new predecessor (a merge)
        # finds the point of that robot's path nearest to it only if the path reaches back.
        seconds = max(self.s.control.delay_s * 3 + 5, self.s.control.history_s)
        selector = robot_key(self.s.fleet, predecessor, "history") + f"?seconds={seconds:.1f}"
        try:
            samples = self._bus.query(selector, PoseEstimate, timeout_s=2.0)
        except ConvoyError as exc:
            log.warning("history query to %s failed: %s", predecessor, exc)
            with self._lock:
                # Measure on the live poses alone (a joiner then waits for the path to come by).
                self._backfilled = self.predecessor == predecessor
            return
        with self._lock:
            if self.predecessor != predecessor:
                return
            # Newest first: each older sample then lands at the history's oldest end, where
            # an insert is cheap (oldest first, each insert rebuilds every newer sample's
            # cumulative values while the control loop waits on this lock).
            for msg in sorted(samples, key=lambda m: m.stamp_ns, reverse=True):
                self._add(msg)
            self._backfilled = True
        log.info("history of %s: %d samples", predecessor, len(samples))

    def _add(self, msg: PoseEstimate) -> None:
        p, tw, r = msg.pose, msg.twist, msg.reference
        point = None if r is None else PathPoint(r.pose.x_m, r.pose.y_m, r.pose.yaw_rad,
                                                 r.twist.v_mps, r.twist.omega_radps)
        self._controller.add(msg.stamp_ns * 1e-9, p.x_m, p.y_m, p.yaw_rad, tw.v_mps,
                             tw.omega_radps, point)

    def _on_pred_pose(self, rec: Received[PoseEstimate]) -> None:
        msg = rec.msg
        with self._lock:
            if msg.sender and msg.sender != self.predecessor:
                return
            self._clock.observe(msg.stamp_ns, rec.recv_mono_ns)
            self._last_mono_ns = rec.recv_mono_ns
            self._latest = msg
            self._add(msg)
        self._on_pose(msg.stamp_ns, rec.recv_ns)

    def predecessor_age_s(self, now_mono_ns: int) -> float:
        """Age of the newest predecessor pose on this robot's clock (s). After a switch of
        predecessor (or to none) and before its first pose, the time since the switch; inf
        before the first predecessor ever sent a pose."""
        with self._lock:
            last = self._last_mono_ns if self._last_mono_ns is not None else (
                self._retarget_mono_ns)
            if last is None:
                return math.inf
            return (now_mono_ns - last) * 1e-9

    def reset_guard(self, v_mps: float = 0.0, omega_radps: float = 0.0) -> None:
        """Restart the guard's rate limits from this command (after a stop or a resume)."""
        with self._lock:
            self._controller.guard.reset(v_mps=v_mps, omega_radps=omega_radps)
            self._fresh_guard = False

    def _brake(self, twist: Twist2D, dt_s: float) -> tuple[float, float]:
        """The robot's speed ramped down at the guard's deceleration (nothing to track yet)."""
        v0, w0 = twist.v_mps, twist.omega_radps
        if v0 <= 0.0:
            return 0.0, 0.0
        v = max(0.0, v0 - self._controller.guard.limits.a_max_mps2 * dt_s)
        return v, w0 * v / v0

    # -- control ----------------------------------------------------------------------------

    def command(self, pose: Pose2D, twist: Twist2D, *, extra_gap_m: float,
                now_mono_ns: int) -> tuple[float, float]:
        """The guarded (v, ω) for this tick. Without predecessor data yet, or while waiting
        for a new predecessor's path to come by, the last command ramped down to a stop."""
        self.reference = None
        with self._lock:
            t_pred = self._clock.to_remote_s(now_mono_ns)
            latest = self._latest
            ctrl = self._controller
            man = self.manoeuvre
            dt_s = 0.0 if self._last_cmd_mono_ns is None else min(
                0.5, (now_mono_ns - self._last_cmd_mono_ns) * 1e-9)
            self._last_cmd_mono_ns = now_mono_ns
        if t_pred is None or latest is None:
            self.gap_m = None
            return self._brake(twist, dt_s)
        with self._lock:
            if self._fresh_guard:
                ctrl.guard.reset(v_mps=twist.v_mps, omega_radps=twist.omega_radps)
                self._fresh_guard = False
            # The gap is measured on the backfilled history: on the first live poses alone
            # the nearest point would be the predecessor's newest one.
            if self._measure and self._backfilled and len(ctrl.history) >= 2 and (
                    now_mono_ns >= self._next_measure_mono_ns):
                self._take_measure(pose, t_pred, now_mono_ns)
            waiting = self._measure
            if not waiting:
                man.step(dt_s)
            ctrl.law.delay_s = max(man.delay_s, 1e-3)
        dx = latest.pose.x_m - pose.x_m
        dy = latest.pose.y_m - pose.y_m
        centre_m = math.hypot(dx, dy)
        self.gap_m = centre_m - 2.0 * self.s.geometry.radius_m
        if waiting:
            # Not on the new predecessor's path yet: stand (and measure again) until it is.
            with self._lock:
                ctrl.guard.reset(v_mps=max(0.0, twist.v_mps), omega_radps=twist.omega_radps)
            return self._brake(twist, dt_s)
        ahead = dx * math.cos(pose.yaw_rad) + dy * math.sin(pose.yaw_rad) > 0.0
        # DEGRADED widens the gap: the guard sees the robot ahead as that much closer.
        gap_in = centre_m - extra_gap_m if ahead else None
        # The law tracks the path shifted by the manoeuvre's lateral offset.
        x, y, yaw = shifted_pose(pose.x_m, pose.y_m, pose.yaw_rad, man.offset_m)
        bodies = self._bodies.bodies(now_mono_ns)
        with self._lock:
            cmd = ctrl.step(FollowerInputs(x, y, yaw, twist.v_mps, twist.omega_radps, gap_in),
                            t_pred, bodies=bodies, pose=(pose.x_m, pose.y_m, pose.yaw_rad))
        v, w = cmd.v_mps, cmd.omega_radps
        # The law saw the pose shifted by the manoeuvre's offset: hand the point down only if
        # the robot itself is on it.
        ref = ctrl.near(cmd.reference, pose.x_m, pose.y_m)
        if ref is not None:
            self.reference = PathReference(
                pose=Pose2D(x_m=ref.x_m, y_m=ref.y_m, yaw_rad=ref.yaw_rad),
                twist=Twist2D(v_mps=ref.v_mps, omega_radps=ref.omega_radps))
        if man.stop and man.in_place:
            self._in_place_s += dt_s
        else:
            self._in_place_s = 0.0
        if man.stop and man.in_place and (self._pulled_out(pose, t_pred)
                                          or self._in_place_s > PULL_OUT_TIMEOUT_S
                                          or self._stop_v_mps is not None):
            # Pulled out: brake to a stop at the manoeuvre's deceleration.
            prev = twist.v_mps if self._stop_v_mps is None else self._stop_v_mps
            self._stop_v_mps = max(0.0, prev - man.limits.decel_mps2 * dt_s)
            v = min(v, self._stop_v_mps)
            w *= v / cmd.v_mps if cmd.v_mps > 1e-6 else 0.0
        self._report_settled(twist.v_mps, now_mono_ns)
        return v, w

    def _take_measure(self, pose: Pose2D, t_pred: float, now_mono_ns: int) -> None:
        """Measure the gap and offset to the new predecessor's path (lock held); keep
        ``_measure`` set while that path does not pass near enough (:func:`join_ready`)."""
        man = self.manoeuvre
        point = nearest_on_path(self._controller.history, pose.x_m, pose.y_m, t_pred)
        # A joiner drives onto the path only near it and one time gap behind its predecessor;
        # a robot re-targeting inside the column opens or closes its gap from wherever it is
        # (its new predecessor is ahead on the same path), once that robot has passed it.
        joining = self.mode is TopologyMode.JOINING
        if not join_ready(point, reach_m=man.limits.join_reach_m if joining else math.inf,
                          min_delay_s=man.base_delay_s if joining else 0.0):
            self._next_measure_mono_ns = now_mono_ns + int(REMEASURE_S * 1e9)
            if not self._waiting:
                self._waiting = True
                log.info("waiting for the path of %s to come by (nearest %s)",
                         self.predecessor, "none" if point is None else
                         f"{point.distance_m:.2f} m, {point.delay_s:.2f} s")
            return
        assert point is not None
        self._waiting = False
        man.start(delay_s=point.delay_s, offset_m=point.offset_m, hold_s=self._wait_s)
        log.info("gap to %s: %.2f s, lateral offset %.2f m", self.predecessor,
                 point.delay_s, point.offset_m)
        self._measure = False

    def _pulled_out(self, pose: Pose2D, t_pred: float) -> bool:
        """Whether the robot itself (not only its reference) stands at its pull-out offset."""
        man = self.manoeuvre
        hist = self._controller.history
        with self._lock:
            if len(hist) < 2:
                return True
            m_ref = hist.moving_time_at(t_pred) - man.delay_s
            ref = hist.smoothed_at(hist.time_at_moving_time(m_ref))
        offset = (-math.sin(ref.yaw_rad) * (pose.x_m - ref.x_m)
                  + math.cos(ref.yaw_rad) * (pose.y_m - ref.y_m))
        target = man.target_offset_m
        return abs(offset) >= abs(target) - man.limits.pulled_out_tol_m

    def _report_settled(self, v_mps: float, now_mono_ns: int) -> None:
        """Tell the authority a JOINING or LEAVING manoeuvre is done (repeated until heard)."""
        man = self.manoeuvre
        if self.mode is TopologyMode.JOINING:
            done = man.in_place
        elif self.mode is TopologyMode.LEAVING:
            done = man.in_place and abs(v_mps) < man.limits.stopped_mps
        else:
            return
        sent = self._settled_sent_mono_ns
        if not done or (sent is not None and now_mono_ns - sent < SETTLED_REPEAT_S * 1e9):
            return
        self._settled_sent_mono_ns = now_mono_ns
        self._bus.publish(robot_key(self.s.fleet, self.s.robot_id, "settled"), TopologyRequest(
            op=TopologyOp.SETTLED, robot=self.s.robot_id, version=self._topology_version,
            sender=self.s.robot_id))
        log.info("%s settled (topology v%d)", self.mode.value, self._topology_version)

    def close(self) -> None:
        """Undeclare the predecessor and fleet pose subscriptions."""
        if self._sub is not None:
            self._sub.close()
            self._sub = None
        self._bodies.close()
