"""The leader's side of the agent: where its motion comes from, its scanner, its map pose.

:class:`LeaderRole` is owned by :class:`robots.agent.Agent`. Sources (``[leader] source``):

``course``
    A scripted velocity profile (:mod:`convoy_runtime.engine.course`). It starts once every robot of
    the leader's column is present on the bus, ``start_delay_s`` after the robot is RUNNING.
    Its clock counts driving ticks only: after a stall or a HOLD it goes on where it stopped.
``bus``
    :class:`VelocityCommand` on the robot's ``cmd`` key, each valid for its ttl (≤ 300 ms)
    from arrival; silence longer than ``planner_silent_s`` makes the supervisor HOLD.
``planner``
    The offboard planner's :class:`Path` on the fleet's ``plan`` key, tracked here by pure
    pursuit (:class:`~convoy_runtime.engine.control.pursuit.PathTracker`), so the leader keeps moving along the last path when the
    laptop's messages stall for a moment. A plan older than ``plan_slow_s`` slows the leader,
    older than ``plan_stop_s`` (or the offboard service's liveliness token gone) stops it, and
    the supervisor HOLDs after ``planner_silent_s``. Goal progress is the planner's business:
    the leader only follows paths.

With ``[lidar] port`` set the leader runs the URG-04LX driver and streams every scan as a
:class:`LaserScan` on its ``scan`` key, with the odometry pose at the scan's time. Its latest
scan also stops it at an obstacle inside its stopping distance (:func:`obstacle_ahead`).

The mapper's :class:`MapCorrection` (map→odom) reaches the pose through
:class:`CorrectionBlender`: each new correction is blended in over ``correction_blend_s``, so
a late, dropped or jumping correction never makes the pose jump.

Robot side: no numpy.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Protocol

from convoy_runtime.engine.bus import Bus, Received
from convoy_runtime.engine.config import AgentSettings
from convoy_runtime.engine.control.pursuit import PathTracker
from convoy_runtime.engine.errors import ConvoyError
from protocols.geometry import compose, wrap_angle
from protocols.keys import fleet_key, robot_key
from protocols.messages import LaserScan, MapCorrection, Path, Pose2D, VelocityCommand

if TYPE_CHECKING:
    from robots.arduino import WheelOdometry
    from robots.urg import UrgDriver, UrgScan

log = logging.getLogger("convoy.leader")


class OdometrySource(Protocol):
    """What the leader reads of the Arduino driver (:class:`robots.arduino.ArduinoLink`): the
    latest wheel odometry, to date each scan."""

    @property
    def odometry(self) -> WheelOdometry: ...


class CorrectionBlender:
    """The map→odom correction the pose uses, moving smoothly towards the newest one.

    Each :meth:`update` starts a linear blend, from the value in use at that moment to the new
    correction, lasting ``blend_s``; so the pose never jumps, and a correction that does not
    arrive simply leaves the last one in force. Thread-safe.

    Args:
        blend_s: how long a blend lasts (s); 0 applies each correction at once.
    """

    def __init__(self, *, blend_s: float) -> None:
        if blend_s < 0:
            raise ValueError("blend_s must be >= 0")
        self._blend_s = blend_s
        self._lock = threading.Lock()
        self._from = (0.0, 0.0, 0.0)
        self._to = (0.0, 0.0, 0.0)
        self._t0_s = -math.inf
        self.updates = 0
        self._last: tuple[tuple[float, float, float], Pose2D] = (self._to, Pose2D())
        """The latest value handed out: once a blend is done (on a follower, always: it gets no
        correction) the same message is handed out again, not built every tick."""

    def _value(self, now_s: float) -> tuple[float, float, float]:
        if self._blend_s <= 0.0:
            return self._to
        f = min(1.0, max(0.0, (now_s - self._t0_s) / self._blend_s))
        a, b = self._from, self._to
        return (a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]),
                wrap_angle(a[2] + f * wrap_angle(b[2] - a[2])))

    def update(self, correction: Pose2D, now_s: float) -> None:
        """Start blending towards ``correction`` at ``now_s`` (monotonic seconds)."""
        with self._lock:
            self._from = self._value(now_s)
            self._to = (correction.x_m, correction.y_m, correction.yaw_rad)
            self._t0_s = now_s
            self.updates += 1

    def value(self, now_s: float) -> Pose2D:
        """The correction to apply at ``now_s`` (monotonic seconds)."""
        with self._lock:
            value = self._value(now_s)
            if value != self._last[0]:
                self._last = (value, Pose2D(x_m=value[0], y_m=value[1], yaw_rad=value[2]))
            return self._last[1]

    @property
    def target(self) -> Pose2D:
        """The newest correction received (where the blend is heading)."""
        with self._lock:
            x, y, yaw = self._to
        return Pose2D(x_m=x, y_m=y, yaw_rad=yaw)


class BeamTable:
    """Cosines and sines of a scan's beam angles, computed once per scan geometry."""

    def __init__(self) -> None:
        self._key: tuple[float, float, int] | None = None
        self._cs: list[tuple[float, float]] = []

    def get(self, angle_min_rad: float, angle_increment_rad: float,
            count: int) -> list[tuple[float, float]]:
        """(cos, sin) of each beam."""
        key = (angle_min_rad, angle_increment_rad, count)
        if key != self._key:
            self._cs = [(math.cos(angle_min_rad + i * angle_increment_rad),
                         math.sin(angle_min_rad + i * angle_increment_rad)) for i in range(count)]
            self._key = key
        return self._cs


def obstacle_ahead(ranges_m: Sequence[float], beams: Sequence[tuple[float, float]], *,
                   mount_x_m: float, half_width_m: float, reach_m: float,
                   range_min_m: float = 0.02) -> float | None:
    """Distance ahead of the axle (m) of the nearest return inside the heading corridor.

    The corridor is the strip ``0 < x ≤ reach_m`` (robot frame, from the axle) and
    ``|y| < half_width_m``. Non-finite ranges, zeros (no return) and ranges under
    ``range_min_m`` are ignored. ``None`` when the corridor is clear.
    """
    nearest: float | None = None
    for r, (c, s) in zip(ranges_m, beams, strict=False):
        if not (range_min_m <= r < math.inf):
            continue
        px = mount_x_m + r * c
        if px <= 0.0 or px > reach_m or abs(r * s) >= half_width_m:
            continue
        if nearest is None or px < nearest:
            nearest = px
    return nearest


def _finite_or_zero(ranges_m: tuple[float, ...]) -> tuple[float, ...]:
    """``ranges_m`` with each non-finite range (no return) as 0.0, the wire's "no return".

    The sum of the ranges is finite only if every range is, so a scan with no return to
    replace is handed on as it is (a sum that overflows takes the per-range path, which
    leaves finite ranges alone).
    """
    if math.isfinite(sum(ranges_m)):
        return ranges_m
    return tuple(r if math.isfinite(r) else 0.0 for r in ranges_m)


class LeaderRole:
    """Produces the leader's (v, ω) each tick; runs its scanner; smooths its map correction.

    Args:
        settings: the robot's configuration.
        bus: the agent's bus.
        link: the Arduino driver (its ``odometry`` dates each scan); ``None`` in tests that
            only exercise the motion sources.
    """

    def __init__(self, settings: AgentSettings, bus: Bus, *,
                 link: OdometrySource | None = None) -> None:
        self.settings = settings
        self._bus = bus
        self._link = link
        ls = settings.leader
        self._lock = threading.Lock()
        self._cmd: tuple[VelocityCommand, int] | None = None  # (command, expiry mono ns)
        self._cmd_last_mono_ns: int | None = None
        self._plan_last_mono_ns: int | None = None
        self._offboard_seen = False
        self._offboard_alive = False
        self.course = None
        self.course_start_mono_s: float | None = None
        self._course_t_s = 0.0  # course time of the last driving tick
        self._course_tick_s: float | None = None  # monotonic time of that tick
        # The most course time one driving tick adds: two periods of the loop, so that a pause
        # (a stall, a HOLD) does not advance the course while its jitter is still followed.
        self._course_step_max_s = 2.0 / settings.publish.pose_rate_hz
        self.correction = CorrectionBlender(blend_s=ls.correction_blend_s)
        self.tracker = PathTracker(
            lookahead_m=ls.lookahead_m, cruise_mps=min(ls.cruise_mps, settings.geometry.max_v_mps),
            max_omega_radps=settings.geometry.max_omega_radps, decel_mps2=settings.safety.decel_mps2,
        )
        self._beams = BeamTable()
        self._nearest: tuple[UrgScan | None, float | None] = (None, None)
        """The scan :meth:`_nearest_ahead` last searched, and what it found."""
        self._urg: UrgDriver | None = None
        self._latest_scan: UrgScan | None = None
        self._scan_mono_ns: int | None = None
        self._scan_key = robot_key(settings.fleet, settings.robot_id, "scan")
        self.scans_published = 0
        self.scan_errors = 0
        self.obstacle_stops = 0
        self.obstacle_blocked = False
        """The latest command wanted to move and the scan stopped it (fault ``obstacle:ahead``)."""
        self._last_v = 0.0
        self._last_cmd_mono_ns: int | None = None
        if ls.source == "course" and settings.role == "leader":
            # The course belongs to the configured leader. A follower that ends up at the
            # head of a column (a split) holds where it stands, or takes velocity commands.
            from convoy_runtime.engine.course import load_course

            self.course = load_course(ls.course)
        bus.subscribe(robot_key(settings.fleet, settings.robot_id, "cmd"), VelocityCommand,
                      self._on_cmd)
        if ls.source == "planner":
            bus.subscribe(fleet_key(settings.fleet, "plan"), Path, self._on_plan)
            bus.watch_presence(fleet_key(settings.fleet, "offboard/alive"), self._on_offboard)

    # -- scanner --------------------------------------------------------------------------

    def open(self) -> None:
        """Start the scanner when ``[lidar] port`` is set (no-op otherwise).

        Raises:
            DeviceError: the scanner cannot be opened or refuses to scan.
        """
        lidar = self.settings.lidar
        if not lidar.port or self._urg is not None:
            return
        from robots.urg import UrgDriver

        urg = UrgDriver(lidar.port, baudrate=lidar.baudrate, on_scan=self._on_scan,
                        clock_ns=time.monotonic_ns)
        urg.start()
        self._urg = urg
        log.info("scanner up on %s (%s)", lidar.port, urg.version.get("PROD", "?"))

    @property
    def has_scanner(self) -> bool:
        """A scanner is configured for this robot."""
        return bool(self.settings.lidar.port)

    def scan_age_s(self, now_mono_ns: int) -> float | None:
        """Age of the newest scan (s): None without a scanner, inf before the first one."""
        if not self.has_scanner:
            return None
        with self._lock:
            last = self._scan_mono_ns
        return math.inf if last is None else (now_mono_ns - last) * 1e-9

    def _odom_at(self, t_mono_ns: int) -> tuple[float, float, float]:
        """The odometry pose (initial pose ∘ wheel odometry) at ``t_mono_ns``, extrapolated
        back from the latest telemetry with its velocity (the gap is about one scan)."""
        ip = self.settings.initial_pose
        start = (ip.x_m, ip.y_m, ip.yaw_rad)
        if self._link is None:
            return start
        odo = self._link.odometry
        dt_s = 0.0 if odo.stamp_ns == 0 else max(-0.5, min(0.5, (odo.stamp_ns - t_mono_ns) * 1e-9))
        d_yaw = odo.omega_radps * dt_s
        mid = odo.yaw_rad - 0.5 * d_yaw
        back = (odo.x_m - odo.v_mps * dt_s * math.cos(mid),
                odo.y_m - odo.v_mps * dt_s * math.sin(mid), wrap_angle(odo.yaw_rad - d_yaw))
        return compose(start, back)

    def _on_scan(self, scan: UrgScan) -> None:
        """URG reader thread: stream the scan; keep it for the obstacle check."""
        measured_ns = scan.measured_ns
        if measured_ns is None or not 0 <= scan.stamp_ns - measured_ns <= 1_000_000_000:
            # No time-stamp mode, or a mapping a sensor reset has made stale: date by arrival.
            measured_ns = scan.stamp_ns - int(self.settings.lidar.scan_latency_s * 1e9)
        with self._lock:
            self._latest_scan = scan
            self._scan_mono_ns = scan.stamp_ns
        try:
            x, y, yaw = self._odom_at(measured_ns)
            wall_ns = time.time_ns() - (time.monotonic_ns() - measured_ns)
            msg = LaserScan(
                angle_min_rad=scan.angle_min_rad, angle_increment_rad=scan.angle_increment_rad,
                range_min_m=scan.range_min_m, range_max_m=scan.range_max_m,
                scan_time_s=scan.scan_period_s,
                ranges_m=_finite_or_zero(scan.ranges_m),
                odom_pose=Pose2D(x_m=x, y_m=y, yaw_rad=yaw),
                stamp_ns=max(0, wall_ns), seq=scan.seq % 2**32, sender=self.settings.robot_id,
            )
            self._bus.publish(self._scan_key, msg)
            self.scans_published += 1
        except (ConvoyError, ValueError) as exc:
            # Streaming is best effort: a scan that cannot go out costs that scan only.
            self.scan_errors += 1
            log.debug("scan %d not published: %s", scan.seq, exc)

    # -- bus callbacks ----------------------------------------------------------------------

    def _on_cmd(self, rec: Received[VelocityCommand]) -> None:
        ttl_ns = min(rec.msg.ttl_ms, self.settings.safety.cmd_ttl_ms) * 1_000_000
        with self._lock:
            self._cmd = (rec.msg, rec.recv_mono_ns + ttl_ns)
            self._cmd_last_mono_ns = rec.recv_mono_ns

    def _on_plan(self, rec: Received[Path]) -> None:
        points = [(p.x_m, p.y_m) for p in rec.msg.poses]
        with self._lock:
            self.tracker.set_path(points)
            self._plan_last_mono_ns = rec.recv_mono_ns

    def _on_offboard(self, key: str, alive: bool) -> None:
        with self._lock:
            self._offboard_alive = alive
            self._offboard_seen = self._offboard_seen or alive
        if not alive:
            log.warning("offboard service gone: stopping")

    def on_correction(self, msg: MapCorrection, recv_mono_ns: int) -> None:
        """A new map→odom correction from the mapper (blended in over ``correction_blend_s``)."""
        self.correction.update(msg.map_from_odom, recv_mono_ns * 1e-9)

    def map_from_odom(self, now_mono_ns: int) -> Pose2D:
        """The correction the pose uses now: ``map_pose = this ∘ odom_pose``."""
        return self.correction.value(now_mono_ns * 1e-9)

    # -- motion -----------------------------------------------------------------------------

    @property
    def waiting_to_start(self) -> bool:
        """A course leader that has not started its course yet."""
        return self.course is not None and self.course_start_mono_s is None

    def start_course(self, now_mono_s: float) -> None:
        """Start the course ``start_delay_s`` from now (the convoy is ready)."""
        if self.course is not None and self.course_start_mono_s is None:
            self.course_start_mono_s = now_mono_s + self.settings.leader.start_delay_s
            log.info("course %s starts in %.1f s", self.course.name, self.settings.leader.start_delay_s)

    @property
    def course_time_s(self) -> float | None:
        """The course clock at the latest driving tick (s; negative during the start delay),
        or None before the course is started or without a course."""
        if self.course is None or self.course_start_mono_s is None:
            return None
        return self._course_t_s

    def _course_time(self, now_s: float) -> float:
        """The course's time at this driving tick. It runs with the monotonic clock from the
        start, but a gap between driving ticks (a stall of the loop, a HOLD until a resume)
        adds at most two loop periods, and a tick after one the leader stood at an obstacle
        adds nothing: the course goes on from where the leader stopped rather than skipping
        what it missed, so the path keeps its shape."""
        start = self.course_start_mono_s
        assert start is not None
        last, self._course_tick_s = self._course_tick_s, now_s
        cap = self._course_step_max_s
        if now_s <= start:  # the start delay
            self._course_t_s = now_s - start
        elif last is None or last <= start:  # the first tick of the course
            self._course_t_s = min(now_s - start, cap)
        elif not self.obstacle_blocked:
            self._course_t_s += min(now_s - last, cap)
        return self._course_t_s

    def command_age_s(self, now_mono_ns: int) -> float | None:
        """Age of the newest bus command or plan (None when the source is the course)."""
        source = self.settings.leader.source
        if source == "course":
            return None
        with self._lock:
            last = self._cmd_last_mono_ns if source == "bus" else self._plan_last_mono_ns
        return math.inf if last is None else (now_mono_ns - last) * 1e-9

    def _plan_scale(self, now_mono_ns: int) -> float:
        """1 while the plan is fresh, down to 0 between ``plan_slow_s`` and ``plan_stop_s``;
        0 once the offboard service's token is gone."""
        ls = self.settings.leader
        with self._lock:
            gone = self._offboard_seen and not self._offboard_alive
        age = self.command_age_s(now_mono_ns)
        if gone or age is None or not math.isfinite(age):
            return 0.0
        if age <= ls.plan_slow_s:
            return 1.0
        span = max(1e-3, ls.plan_stop_s - ls.plan_slow_s)
        return max(0.0, 1.0 - (age - ls.plan_slow_s) / span)

    def _obstacle_limit(self, v_mps: float) -> bool:
        """Whether the latest scan shows a return inside the stopping distance at ``v_mps``."""
        with self._lock:
            scan = self._latest_scan
        if scan is None or v_mps <= 0.0:
            return False
        s = self.settings
        stop_m = v_mps * v_mps / (2.0 * s.safety.decel_mps2) + s.leader.obstacle_margin_m
        nearest = self._nearest_ahead(scan)
        # The nearest return in the corridor at any distance is inside the reach exactly when
        # obstacle_ahead finds one there: the loop runs twice per scan, the search once.
        return nearest is not None and nearest <= s.geometry.radius_m + stop_m

    def _nearest_ahead(self, scan: UrgScan) -> float | None:
        """:func:`obstacle_ahead` of ``scan`` without a reach, once per scan (loop thread)."""
        if self._nearest[0] is not scan:
            s = self.settings
            beams = self._beams.get(scan.angle_min_rad, scan.angle_increment_rad,
                                    len(scan.ranges_m))
            nearest = obstacle_ahead(
                scan.ranges_m, beams, mount_x_m=s.lidar.mount_x_m,
                half_width_m=s.geometry.radius_m + s.leader.corridor_margin_m,
                reach_m=math.inf, range_min_m=scan.range_min_m)
            self._nearest = (scan, nearest)
        return self._nearest[1]

    def command(self, pose: Pose2D, *, now_mono_ns: int) -> tuple[float, float]:
        """The (v, ω) the leader wants this tick (before the safety supervisor's scaling)."""
        now_s = now_mono_ns * 1e-9
        if self.course is not None:
            if self.course_start_mono_s is None:
                v, w = 0.0, 0.0
            else:
                v, w = self.course.command_at(self._course_time(now_s))
        elif self.settings.leader.source == "planner":
            v, w = self._track(pose, now_mono_ns)
        else:
            with self._lock:
                cmd = self._cmd
            v, w = (0.0, 0.0) if cmd is None or now_mono_ns > cmd[1] else (
                cmd[0].v_mps, cmd[0].omega_radps)
        blocked = v > 0.0 and self._obstacle_limit(v)
        if blocked:
            if not self.obstacle_blocked:
                # Once per stop, also when the leader is blocked before it ever moved.
                self.obstacle_stops += 1
                log.warning("obstacle inside the stopping distance: stop")
            v = 0.0
        self.obstacle_blocked = blocked
        self._last_v = v
        return v, w

    def _track(self, pose: Pose2D, now_mono_ns: int) -> tuple[float, float]:
        scale = self._plan_scale(now_mono_ns)
        with self._lock:
            v, w = self.tracker.command(pose.x_m, pose.y_m, pose.yaw_rad)
        last_ns = self._last_cmd_mono_ns
        self._last_cmd_mono_ns = now_mono_ns
        if last_ns is not None:
            # Ramp up at the acceleration limit; slowing down is never limited here.
            dt_s = max(0.0, min(0.2, (now_mono_ns - last_ns) * 1e-9))
            v_max = self._last_v + self.settings.geometry.max_accel_mps2 * dt_s
            if v > v_max:
                w *= v_max / v
                v = v_max
        return v * scale, w * scale

    def close(self) -> None:
        """Stop and close the scanner (subscriptions close with the bus)."""
        urg, self._urg = self._urg, None
        if urg is not None:
            try:
                urg.close()
            except ConvoyError as exc:
                log.warning("scanner close: %s", exc)
