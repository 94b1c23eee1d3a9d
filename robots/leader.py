"""The leader's side of the agent: where its motion comes from.

:class:`LeaderRole` is owned by :class:`robots.agent.Agent`. Sources (``[leader] source``):

``course``
    A scripted velocity profile (:mod:`convoy_runtime.course`). It starts once every robot of
    the leader's column is present on the bus, ``start_delay_s`` after the robot is RUNNING.
``bus``
    :class:`VelocityCommand` on the robot's ``cmd`` key, each valid for its ttl (≤ 300 ms)
    from arrival; silence longer than ``planner_silent_s`` makes the supervisor HOLD.

Robot side: no numpy.
"""

from __future__ import annotations

import logging
import math
import threading

from convoy_runtime.bus import Bus, Received
from convoy_runtime.config import AgentSettings
from protocols.keys import robot_key
from protocols.messages import Pose2D, VelocityCommand

log = logging.getLogger("convoy.leader")


class LeaderRole:
    """Produces the leader's (v, ω) each tick."""

    def __init__(self, settings: AgentSettings, bus: Bus) -> None:
        self.s = settings
        self._bus = bus
        self._lock = threading.Lock()
        self._cmd: tuple[VelocityCommand, int] | None = None  # (command, expiry mono ns)
        self._cmd_last_mono_ns: int | None = None
        self.course = None
        self.course_start_mono_s: float | None = None
        if settings.leader.source == "course":
            from convoy_runtime.course import load_course

            self.course = load_course(settings.leader.course)
        bus.subscribe(robot_key(settings.fleet, settings.robot_id, "cmd"), VelocityCommand,
                      self._on_cmd)

    def _on_cmd(self, rec: Received[VelocityCommand]) -> None:
        ttl_ns = min(rec.msg.ttl_ms, self.s.safety.cmd_ttl_ms) * 1_000_000
        with self._lock:
            self._cmd = (rec.msg, rec.recv_mono_ns + ttl_ns)
            self._cmd_last_mono_ns = rec.recv_mono_ns

    @property
    def waiting_to_start(self) -> bool:
        """A course leader that has not started its course yet."""
        return self.course is not None and self.course_start_mono_s is None

    def start_course(self, now_mono_s: float) -> None:
        """Start the course ``start_delay_s`` from now (the convoy is ready)."""
        if self.course is not None and self.course_start_mono_s is None:
            self.course_start_mono_s = now_mono_s + self.s.leader.start_delay_s
            log.info("course %s starts in %.1f s", self.course.name, self.s.leader.start_delay_s)

    def command_age_s(self, now_mono_ns: int) -> float | None:
        """Age of the newest bus command (None when the source is not the bus)."""
        if self.s.leader.source == "course":
            return None
        with self._lock:
            last = self._cmd_last_mono_ns
        return math.inf if last is None else (now_mono_ns - last) * 1e-9

    def command(self, pose: Pose2D, *, now_mono_ns: int) -> tuple[float, float]:
        """The (v, ω) the leader wants this tick (before the safety supervisor's scaling)."""
        now_s = now_mono_ns * 1e-9
        if self.course is not None:
            if self.course_start_mono_s is None:
                return 0.0, 0.0
            return self.course.command_at(now_s - self.course_start_mono_s)
        with self._lock:
            cmd = self._cmd
        if cmd is None or now_mono_ns > cmd[1]:
            return 0.0, 0.0
        return cmd[0].v_mps, cmd[0].omega_radps

    def close(self) -> None:
        """Nothing to release (subscriptions close with the bus)."""
