"""The follower's side of the agent: its predecessor's stream, history and control law.

:class:`FollowerRole` is owned by :class:`robots.agent.Agent`. It subscribes to the pose of the
robot the topology names as its predecessor, keeps that robot's history (backfilled from its
``history`` queryable when it (re)targets), maps its own clock onto the predecessor's time line
(:class:`convoy_runtime.clock.ClockMap`) and, each tick, asks the configured control law for a
guarded command. Robot side: no numpy.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable
from typing import Any

from convoy_runtime.bus import Bus, Received, Subscription
from convoy_runtime.clock import ClockMap
from convoy_runtime.config import AgentSettings
from convoy_runtime.errors import ConvoyError
from protocols.keys import robot_key
from protocols.messages import Pose2D, PoseEstimate, Twist2D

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
        self.gap_m: float | None = None
        """Body-to-body distance to the predecessor at the last tick (None: unknown)."""

    def _make_controller(self) -> Any:
        from convoy_runtime.control import make_controller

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
        }
        if c.controller == "paper":
            params.update(k1=c.k1, k2=c.k2)
        return make_controller(c.controller, **params)

    # -- predecessor ------------------------------------------------------------------------

    def retarget(self, predecessor: str | None) -> None:
        """Follow ``predecessor`` from now on (None: nobody; the robot stays stopped)."""
        if predecessor == self.predecessor:
            return
        log.info("following %s", predecessor or "nobody")
        if self._sub is not None:
            self._sub.close()
            self._sub = None
        with self._lock:
            self.predecessor = predecessor
            self._clock.reset()
            self._last_mono_ns = None
            self._latest = None
            self._controller = self._make_controller()
        if predecessor is None:
            return
        self._sub = self._bus.subscribe(
            robot_key(self.s.fleet, predecessor, "pose"), PoseEstimate, self._on_pred_pose
        )
        threading.Thread(target=self._backfill, args=(predecessor,), name="backfill",
                         daemon=True).start()

    def _backfill(self, predecessor: str) -> None:
        """Join late: fill the history from the predecessor's queryable."""
        seconds = self.s.control.delay_s * 3 + 5
        selector = robot_key(self.s.fleet, predecessor, "history") + f"?seconds={seconds:.1f}"
        try:
            samples = self._bus.query(selector, PoseEstimate, timeout_s=2.0)
        except ConvoyError as exc:
            log.warning("history query to %s failed: %s", predecessor, exc)
            return
        with self._lock:
            if self.predecessor != predecessor:
                return
            for msg in samples:
                self._add(msg)
        log.info("history of %s: %d samples", predecessor, len(samples))

    def _add(self, msg: PoseEstimate) -> None:
        p, tw = msg.pose, msg.twist
        self._controller.history.add(msg.stamp_ns * 1e-9, p.x_m, p.y_m, p.yaw_rad,
                                     tw.v_mps, tw.omega_radps)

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
        """Age of the newest predecessor pose on this robot's clock (inf: none, or no one)."""
        with self._lock:
            if self.predecessor is None or self._last_mono_ns is None:
                return math.inf
            return (now_mono_ns - self._last_mono_ns) * 1e-9

    def reset_guard(self, v_mps: float = 0.0, omega_radps: float = 0.0) -> None:
        """Restart the guard's rate limits from this command (after a stop or a resume)."""
        with self._lock:
            self._controller.guard.reset(v_mps=v_mps, omega_radps=omega_radps)

    # -- control ----------------------------------------------------------------------------

    def command(self, pose: Pose2D, twist: Twist2D, *, extra_gap_m: float,
                now_mono_ns: int) -> tuple[float, float]:
        """The guarded (v, ω) for this tick; (0, 0) without predecessor data."""
        from convoy_runtime.control import FollowerInputs

        with self._lock:
            t_pred = self._clock.to_remote_s(now_mono_ns)
            latest = self._latest
            ctrl = self._controller
        if t_pred is None or latest is None:
            self.gap_m = None
            return 0.0, 0.0
        dx = latest.pose.x_m - pose.x_m
        dy = latest.pose.y_m - pose.y_m
        centre_m = math.hypot(dx, dy)
        self.gap_m = centre_m - 2.0 * self.s.geometry.radius_m
        ahead = dx * math.cos(pose.yaw_rad) + dy * math.sin(pose.yaw_rad) > 0.0
        # DEGRADED widens the gap: the guard sees the robot ahead as that much closer.
        gap_in = centre_m - extra_gap_m if ahead else None
        with self._lock:
            cmd = ctrl.step(FollowerInputs(pose.x_m, pose.y_m, pose.yaw_rad, twist.v_mps,
                                           twist.omega_radps, gap_in), t_pred)
        return cmd.v_mps, cmd.omega_radps

    def close(self) -> None:
        """Undeclare the predecessor subscription."""
        if self._sub is not None:
            self._sub.close()
            self._sub = None
