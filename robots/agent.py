"""The robot agent: ``convoy agent --config r1.toml`` (or ``python -m robots.agent``).

One process per robot. It opens the Arduino (any pyserial URL), joins the Zenoh network,
declares its presence, and runs one control loop:

- every robot publishes its pose estimate and odometry (``pose_rate_hz``), its status and a
  liveliness token, and answers history queries for late-joining followers;
- the **leader** drives a scripted course, or velocity commands from the bus;
- a **follower** finds its predecessor in the convoy topology on the bus (so the order can
  change while running), keeps its predecessor's pose history, takes the reference at ``t - T``
  on the predecessor's own time line (:mod:`convoy_runtime.engine.clock`), applies the configured
  control law under the distance guard, and sends SET_WHEELS with a short ttl.

The safety supervisor (:mod:`convoy_runtime.engine.safety`) decides every tick whether the robot
may move. On SIGINT/SIGTERM the motors are commanded to stop first, then everything closes.
Robot side: nothing here imports numpy.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import os
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

from convoy_runtime.engine.bus import Bus, Publisher, Received
from convoy_runtime.engine.config import AgentSettings, load_settings
from convoy_runtime.engine.errors import ConvoyError
from convoy_runtime.engine.safety import (
    STALL_REPEAT_S,
    STALL_SETTLE_S,
    SafetyInputs,
    SafetyLimits,
    SafetySupervisor,
)
from protocols.geometry import Pose, compose, inverse, wrap_angle
from protocols.keys import fleet_key, robot_key, robot_of, robot_wildcard
from protocols.messages import (
    ConvoyTopology,
    MapCorrection,
    Odometry,
    OperatorAction,
    OperatorCommand,
    PathReference,
    Pose2D,
    PoseEstimate,
    RobotState,
    RobotStatus,
    Role,
    Twist2D,
)
from robots.camera import CameraStreamer, start_camera
from robots.follower import FollowerRole
from robots.leader import LeaderRole
from robots.pose_store import (
    MOVED_M,
    PoseStore,
    StartDecision,
    StartKind,
    UnreadableStore,
    decide_start,
)

if TYPE_CHECKING:
    from robots.arduino import ArduinoLink, FrameSentCallback, WheelOdometry

log = logging.getLogger("convoy.agent")

_REARM_STATES = frozenset({RobotState.READY, RobotState.HOLD})
"""States in which a board whose motor watchdog tripped is armed again by the agent (the
robot stands; a trip while RUNNING leads to READY (safety rule 6a) or HOLD first)."""
_STOP_STATES = frozenset({RobotState.HOLD, RobotState.ESTOP, RobotState.FAULT})
"""Entering one of these is logged as a warning."""

_STATUS_REJECTED_MAX = 128
"""Rejection labels one RobotStatus carries (``RobotStatus.rejected``)."""

EXIT_OK = 0
EXIT_CONFIG = 2
EXIT_RUNTIME = 3
EXIT_CRASH = 4
"""The control tick or a bus callback raised: the board was sent ESTOP, FAULT was published
once and the process exits, so that systemd restarts it (``docs/safety.md``, a dead loop)."""

FALLBACK_SLACK_MAX_S = 0.025
"""Longest wait past the period for a follower's next predecessor pose before the loop ticks
on its own (s); at most half the period."""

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


def _xyz(pose: Pose2D) -> Pose:
    """``pose`` as the ``(x, y, yaw)`` of :mod:`protocols.geometry`."""
    return (pose.x_m, pose.y_m, pose.yaw_rad)


def arduino_link(settings: AgentSettings, on_frame_sent: FrameSentCallback) -> ArduinoLink:
    """The Arduino driver of ``settings`` (``[serial]``, ``[geometry]``, the command ttl as
    the board's watchdog), not opened yet."""
    from robots.arduino import ArduinoLink

    return ArduinoLink(
        settings.serial.port,
        wheel_radius_m=settings.geometry.wheel_radius_m,
        wheel_base_m=settings.geometry.wheel_base_m,
        ticks_per_rev=settings.geometry.ticks_per_rev,
        baudrate=settings.serial.baudrate,
        hello_timeout_s=settings.serial.hello_timeout_s,
        watchdog_ms=settings.safety.cmd_ttl_ms,
        on_frame_sent=on_frame_sent,
    )


STOP_WAIT_S = 0.5
"""On its way out the agent waits this long at most for the wheels to stand before it stores
its last pose."""

RESUMED_GAP_MARGIN_M = 0.10
"""A robot resumed from a pose stored by a process that ended unannounced (a SIGKILL: its
coast is a prediction) keeps this much more gap to the robot ahead, until an operator sets its
pose: the prediction may be off by as much (``docs/safety.md``, a restarted agent)."""

POSE_UNKNOWN = "pose:unknown"
"""The fault of a robot that does not know where it stands: it stays READY, publishes no pose,
and waits for ``convoy pose`` (``docs/safety.md``, a restarted agent)."""


class LatencyLog:
    """Pose-arrival → SET_WHEELS-sent latencies (ms), for ``convoy bench agent``."""

    def __init__(self, capacity: int = 20000) -> None:
        self.pose_to_wheels_ms: collections.deque[float] = collections.deque(maxlen=capacity)
        self.arrival_to_wheels_ms: collections.deque[float] = collections.deque(maxlen=capacity)
        self.pending: tuple[int, int] | None = None  # (pose stamp wall ns, arrival wall ns)

    def frame_sent(self, t_wall_ns: int) -> None:
        if self.pending is not None:
            stamp_ns, arrival_ns = self.pending
            self.pose_to_wheels_ms.append((t_wall_ns - stamp_ns) * 1e-6)
            self.arrival_to_wheels_ms.append((t_wall_ns - arrival_ns) * 1e-6)
            self.pending = None


STAMP_WINDOW_S = 86_400.0
"""A message a robot acts on is stamped within a day of the robot's own wall clock (s).

Clocks of different robots need not agree (``protocols/messages.py``), but a day apart is no
clock offset: it is a replay of an old recording, or a broken or hostile sender."""


class _AgentBus:
    """The agent's bus as its roles see it.

    - Live inputs only: a received message (or history reply) stamped more than
      :data:`STAMP_WINDOW_S` away from this robot's wall clock is rejected and counted as
      ``<subject>:range:stamp_ns`` (a recording keeps its stamps; only a robot acting on one
      checks them against now).
    - Every callback registered on it (subscribers, presence watchers, query handlers) is
      wrapped so that an exception in it ends the agent: the bus alone would log and count
      the exception and go on, leaving a robot whose state stopped changing while its process
      looks alive.
    """

    def __init__(self, bus: Bus, on_crash: Callable[[str, BaseException], None]) -> None:
        self._bus = bus
        self._on_crash = on_crash
        self._window_ns = int(STAMP_WINDOW_S * 1e9)

    def _live(self, key: str, stamp_ns: int, now_ns: int) -> bool:
        if abs(stamp_ns - now_ns) <= self._window_ns:
            return True
        self._bus.stats.reject(key, "range:stamp_ns")
        log.debug("rejected a message on %s stamped %.0f s from now", key,
                  (stamp_ns - now_ns) * 1e-9)
        return False

    def __getattr__(self, name: str) -> Any:
        return getattr(self._bus, name)

    def _guard(self, where: str, fn: Callable[..., Any], fallback: Any = None
               ) -> Callable[..., Any]:
        on_crash = self._on_crash

        def guarded(*args: Any) -> Any:
            try:
                return fn(*args)
            except Exception as exc:
                on_crash(where, exc)
                return fallback

        return guarded

    def subscribe(self, key_expr: str, msg_type: Any, callback: Callable[..., None],
                  **kwargs: Any) -> Any:
        guarded = self._guard(f"callback {key_expr}", callback)

        def live(rec: Received[Any]) -> None:
            if self._live(rec.key, rec.msg.stamp_ns, rec.recv_ns):
                guarded(rec)

        return self._bus.subscribe(key_expr, msg_type, live, **kwargs)

    def query(self, selector: str, msg_type: Any, *, timeout_s: float = 1.0) -> list[Any]:
        replies = self._bus.query(selector, msg_type, timeout_s=timeout_s)
        now_ns = time.time_ns()
        key = selector.partition("?")[0]
        return [m for m in replies if self._live(key, m.stamp_ns, now_ns)]

    def serve(self, key_expr: str, handler: Callable[..., Any]) -> Any:
        return self._bus.serve(key_expr, self._guard(f"query handler {key_expr}", handler, []))

    def watch_presence(self, key_expr: str, callback: Callable[..., None], **kwargs: Any) -> Any:
        return self._bus.watch_presence(
            key_expr, self._guard(f"presence callback {key_expr}", callback), **kwargs)


class Agent:
    """One robot's agent. ``run(stop)`` blocks until ``stop`` is set or a fatal error.

    The robot leads when the topology puts it at index 0 of its column and follows
    otherwise; before any topology arrives, ``role`` in its config decides.

    Args:
        settings: the robot's configuration.
        bus: an open bus (tests pass a MemoryBus); by default a Zenoh session is opened.
        link: the Arduino driver; by default one for ``settings.serial.port`` (opened by
            :meth:`run`).
    """

    def __init__(self, settings: AgentSettings, *, bus: Bus | None = None,
                 link: ArduinoLink | None = None) -> None:
        self.settings = settings
        self.robot_id = settings.robot_id
        self.fleet = settings.fleet
        self.role = Role(settings.role)
        self._bus = bus
        self.latency = LatencyLog()
        self._link = link if link is not None else arduino_link(settings, self._on_frame_sent)
        # The supervisor counts its windows in ticks: those of this agent's loop rate.
        rate_hz = settings.publish.pose_rate_hz
        self.supervisor = SafetySupervisor(SafetyLimits(
            stall_settle_ticks=max(1, math.ceil(STALL_SETTLE_S * rate_hz)),
            stall_repeat_ticks=math.ceil(STALL_REPEAT_S * rate_hz),
            predecessor_degraded_s=settings.safety.predecessor_degraded_s,
            predecessor_hold_s=settings.safety.predecessor_hold_s,
            planner_silent_s=settings.safety.planner_silent_s,
            scan_stale_s=settings.safety.scan_stale_s,
            loop_stall_s=settings.safety.loop_stall_s,
            stall_recover_s=settings.safety.stall_recover_s,
        ))
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._new_pose = False
        self._topology: ConvoyTopology | None = None
        self._map_from_odom = Pose2D()
        self._own_history: collections.deque[PoseEstimate] = collections.deque(
            maxlen=max(10, int(settings.control.history_s * settings.publish.pose_rate_hz))
        )
        self._present: set[str] = set()
        self._column_seen_mono_ns: int | None = None
        self._logged_state: RobotState | None = None
        self._stall_recoveries_logged = 0
        self._recovered_mono_ns = 0
        self._last_cmd = (0.0, 0.0)
        self._faults: tuple[str, ...] = ()
        self._estop_sent = False
        self._status_seq = 0
        self._clock_offset_ns = clock_offset_ns_from_env()
        self._board_resets_seen = 0
        self._rearm_after_ns = 0
        self.leader: LeaderRole | None = None
        self.follower: FollowerRole | None = None
        self.camera: CameraStreamer | None = None
        self._stop = threading.Event()
        self._crash: tuple[str, BaseException] | None = None
        self._crash_lock = threading.Lock()
        ip = settings.initial_pose
        self._start_pose: Pose2D | None = Pose2D(x_m=ip.x_m, y_m=ip.y_m, yaw_rad=ip.yaw_rad)
        """The map-frame pose of the odometry's origin (None: unknown, ``pose:unknown``)."""
        self._moved_base_m = 0.0
        """Wheel travel of the odometry when the pose was last set (``moved`` counts from it)."""
        self._resumed_moved = False
        """The pose was resumed from a robot that had moved: it stays "moved" (only a pose an
        operator or the configuration set makes a standing robot's stored pose trusted)."""
        self._pose_store: PoseStore | None = None
        self.start_decision: StartDecision | None = None
        self._gap_margin_m = 0.0
        """Extra gap kept for an uncertain resumed pose (:data:`RESUMED_GAP_MARGIN_M`)."""

    # -- wiring ---------------------------------------------------------------------------

    def _key(self, subject: str) -> str:
        return robot_key(self.fleet, self.robot_id, subject)

    def _open(self) -> None:
        s = self.settings
        # The Arduino first: a missing device is reported at once, while the router may
        # legitimately come up later (the bus waits for it).
        self._link.open()
        if self._bus is None:
            from convoy_runtime.engine.bus.zenoh_bus import ZenohBus

            self._bus = ZenohBus(s.zenoh, node_id=self.robot_id, stop=self._stop)
        roles_bus = cast(Bus, _AgentBus(self._bus, self._crashed))
        self.leader = LeaderRole(s, roles_bus, link=self._link)
        self.follower = FollowerRole(s, roles_bus, self._on_pred_pose)
        self.leader.open()
        if s.camera.source:
            # Monitoring only: the streamer opens the camera on its own thread and retries, so
            # a missing camera never delays or stops the robot.
            self.camera = start_camera(s.camera, self._bus, fleet=self.fleet,
                                       robot_id=self.robot_id, stamp_ns=self._stamp_ns)

    def _declare(self) -> None:
        assert self._bus is not None
        bus = cast(Bus, _AgentBus(self._bus, self._crashed))
        bus.declare_token(self._key("alive"))
        bus.subscribe(fleet_key(self.fleet, "topology"), ConvoyTopology, self._on_topology)
        bus.subscribe(fleet_key(self.fleet, "operator"), OperatorCommand, self._on_operator)
        bus.subscribe(self._key("correction"), MapCorrection, self._on_correction)
        bus.serve(self._key("history"), self._on_history_query)
        bus.watch_presence(robot_wildcard(self.fleet, "alive"), self._on_presence)

    # -- callbacks (transport threads: keep short) -------------------------------------------

    def _crashed(self, where: str, exc: BaseException) -> None:
        """A callback or the tick raised: the loop ends at its next wake-up (the first crash
        is the one reported)."""
        with self._crash_lock:
            if self._crash is None:
                self._crash = (where, exc)
        # Not blocking on the loop's lock: the crash may come from a thread that holds it.
        if self._wake.acquire(timeout=0.05):
            try:
                self._wake.notify()
            finally:
                self._wake.release()

    def _on_frame_sent(self, frame_type: Any, seq: int, t_ns: int) -> None:
        if getattr(frame_type, "name", None) == "SET_WHEELS":
            self.latency.frame_sent(time.time_ns())

    def _on_pred_pose(self, stamp_ns: int, arrival_ns: int) -> None:
        with self._wake:
            self.latency.pending = (stamp_ns, arrival_ns)
            self._new_pose = True
            self._wake.notify()

    def _on_presence(self, key: str, alive: bool) -> None:
        robot = robot_of(key)
        if robot is None:
            return  # the world's or the offboard service's token: not a robot
        with self._lock:
            if alive:
                self._present.add(robot)
            else:
                self._present.discard(robot)

    def _on_topology(self, rec: Received[ConvoyTopology]) -> None:
        topo = rec.msg
        with self._lock:
            if self._topology is not None and topo.version <= self._topology.version:
                return  # late or repeated: never reorder on an old version
            self._topology = topo
            found = topo.locate(self.robot_id)
            if found is not None:
                # The head of a column leads; JOINING / LEAVING robots ahead are skipped
                # (docs/topology.md), so that is the first robot with no target.
                leads = topo.predecessor_of(self.robot_id) is None
                self.role = Role.LEADER if leads else Role.FOLLOWER
        if self.follower is not None:
            self.follower.apply_topology(topo, follows=self.role is Role.FOLLOWER)

    def _on_operator(self, rec: Received[OperatorCommand]) -> None:
        cmd = rec.msg
        if not cmd.applies_to(self.robot_id):
            return
        if cmd.action is OperatorAction.POSE:
            self._set_pose(cmd)
            return
        with self._lock:
            if cmd.action is OperatorAction.ESTOP:
                self.supervisor.estop(cmd.reason or "operator estop")
            elif cmd.action is OperatorAction.HOLD:
                self.supervisor.hold(cmd.reason or "operator hold")
            elif cmd.action is OperatorAction.RESUME and self.supervisor.resume():
                self._estop_sent = False
            elif (cmd.action is OperatorAction.RESUME_INPUTS
                  and not self.supervisor.resume_inputs()):
                # An operator's HOLD or ESTOP (or no HOLD at all): not the authority's to lift.
                log.info("topology resume ignored in %s", self.supervisor.state.value)
                return
        log.warning("operator %s (%s)", cmd.action.value, cmd.reason or "no reason given")
        if cmd.action is OperatorAction.ESTOP:
            self._link.estop()
        elif cmd.action in (OperatorAction.RESUME, OperatorAction.RESUME_INPUTS):
            if self.follower is not None:
                self.follower.reset_guard()
            try:
                self._link.arm()
            except ConvoyError as exc:
                log.warning("re-arm after resume failed: %s", exc)

    def _on_correction(self, rec: Received[MapCorrection]) -> None:
        # The leader blends each correction in over ~1 s, so the pose never jumps.
        if self.leader is not None:
            self.leader.on_correction(rec.msg, rec.recv_mono_ns)
        with self._lock:
            self._map_from_odom = rec.msg.map_from_odom

    def _on_history_query(self, key: str, params: dict[str, str]) -> list[tuple[str, PoseEstimate]]:
        try:
            seconds = float(params.get("seconds", "30"))
        except ValueError:
            seconds = 30.0
        cutoff = self._stamp_ns() - int(seconds * 1e9)
        with self._lock:
            samples = [m for m in self._own_history if m.stamp_ns >= cutoff]
        return [(key, m) for m in samples]

    # -- control loop -----------------------------------------------------------------------

    def _decide_start(self) -> None:
        """Where this robot starts from: the configured pose, its stored last pose, or
        nowhere (``robots/pose_store.py``)."""
        state = self.settings.state
        if state.dir is None:
            return
        store = PoseStore(state.dir / f"{self.robot_id}.pose.json")
        ip = self.settings.initial_pose
        try:
            stored, unreadable = store.load(), ""
        except UnreadableStore as exc:
            stored, unreadable = None, str(exc)
        decision = decide_start(stored, configured=(ip.x_m, ip.y_m, ip.yaw_rad),
                                now_ns=time.time_ns(), boot=store.boot,
                                resume_window_s=state.resume_window_s, unreadable=unreadable)
        self.start_decision = decision
        self._pose_store = store
        if decision.pose is None:
            self._start_pose = None
            log.warning("pose unknown: %s; the robot stays READY until an operator sets its "
                        "pose (convoy pose %s --xy X,Y --yaw YAW)", decision.reason,
                        self.robot_id)
        else:
            x, y, yaw = decision.pose
            self._start_pose = Pose2D(x_m=x, y_m=y, yaw_rad=wrap_angle(yaw))
            log.log(logging.WARNING if decision.kind is StartKind.RESUMED else logging.INFO,
                    "start pose (%.3f, %.3f, %.3f): %s", x, y, yaw, decision.reason)
            self._resumed_moved = decision.kind is StartKind.RESUMED
            if self._resumed_moved and stored is not None and stored.coast_s > 0.0:
                self._gap_margin_m = RESUMED_GAP_MARGIN_M
                log.warning("the last pose was stored while driving (the process ended "
                            "unannounced): keeping %.2f m more gap until an operator sets the "
                            "pose", RESUMED_GAP_MARGIN_M)
            # The file says at once where this robot stands.
            store.save(x, y, yaw, moved=self._resumed_moved)
        store.start()

    def _set_pose(self, cmd: OperatorCommand) -> None:
        """An operator's ``pose`` order: from now on the robot stands at ``cmd.pose`` (or at
        its configured initial pose). Only a standing robot takes it."""
        ip = self.settings.initial_pose
        given = cmd.pose or Pose2D(x_m=ip.x_m, y_m=ip.y_m, yaw_rad=ip.yaw_rad)
        if len(cmd.targets) != 1:
            log.warning("a pose order must name exactly one robot (got %s): ignored",
                        list(cmd.targets) or "all")
            return
        with self._lock:
            state = self.supervisor.state
        if state in (RobotState.RUNNING, RobotState.DEGRADED):
            log.warning("pose order ignored: the robot is %s (hold it first)", state.value)
            return
        odo = self._link.odometry
        correction = self._correction(time.monotonic_ns())
        # correction ∘ start ∘ odo = given, so start = correction⁻¹ ∘ given ∘ odo⁻¹.
        x, y, yaw = compose(inverse(_xyz(correction)),
                            compose(_xyz(given), inverse((odo.x_m, odo.y_m, odo.yaw_rad))))
        start = Pose2D(x_m=x, y_m=y, yaw_rad=yaw)
        with self._lock:
            self._start_pose = start
            self._moved_base_m = abs(odo.left_m) + abs(odo.right_m)
            self._resumed_moved = False
            self._gap_margin_m = 0.0
        if self._pose_store is not None:
            self._pose_store.save(given.x_m, given.y_m, given.yaw_rad, moved=False)
        log.warning("pose set by the operator: (%.3f, %.3f, %.3f)%s", given.x_m, given.y_m,
                    given.yaw_rad, "" if cmd.pose else " (the configured initial pose)")

    def _correction(self, now_mono_ns: int) -> Pose2D:
        if self.leader is not None:
            return self.leader.map_from_odom(now_mono_ns)
        with self._lock:
            return self._map_from_odom

    def _stamp_ns(self) -> int:
        """This robot's wall clock for message stamps (shifted by the test clock offset)."""
        return time.time_ns() + self._clock_offset_ns

    def _own_pose(self) -> tuple[Pose2D, Twist2D, WheelOdometry]:
        """This robot's map-frame pose and twist, and its odometry (with the pose unknown,
        the pose is the odometry's own, which is never published)."""
        odo = self._link.odometry
        with self._lock:
            start = self._start_pose or Pose2D()
        correction = self._correction(time.monotonic_ns())
        x, y, yaw = compose(_xyz(correction),
                            compose(_xyz(start), (odo.x_m, odo.y_m, odo.yaw_rad)))
        return Pose2D(x_m=x, y_m=y, yaw_rad=yaw), Twist2D(v_mps=odo.v_mps,
                                                          omega_radps=odo.omega_radps), odo

    def _publish_pose(self, pose: Pose2D, twist: Twist2D, odo: WheelOdometry, seq: int, *,
                      stamp_ns: int, reference: PathReference | None = None) -> None:
        """Publish this robot's pose estimate (with the follower law's reference for this
        tick, if it ran) and odometry, stamped ``stamp_ns`` (wall ns)."""
        assert self._bus is not None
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
        with self._lock:
            self._own_history.append(msg)

    def _column(self) -> tuple[set[str], set[str]] | None:
        """The robots of this robot's column other than itself, and the robots present on the
        bus (liveliness); None when it is in no column (or there is no topology yet)."""
        with self._lock:
            topo = self._topology
            present = set(self._present)
        found = None if topo is None else topo.locate(self.robot_id)
        if found is None:
            return None
        return set(found[0].robots) - {self.robot_id}, present

    def _column_present(self) -> bool:
        """Every robot of this robot's column is on the bus (a course leader waits for it)."""
        column = self._column()
        return column is not None and column[0] <= column[1]

    def _column_age_s(self, now_mono_ns: int) -> float | None:
        """Leaders: seconds since another robot of this robot's column was last present on
        the bus (inf: never); None with no topology or a column of one."""
        column = self._column()
        if column is None or not column[0]:
            return None
        others, present = column
        if others & present:
            self._column_seen_mono_ns = now_mono_ns
        if self._column_seen_mono_ns is None:
            return math.inf
        return (now_mono_ns - self._column_seen_mono_ns) * 1e-9

    def _stopping(self, dt_s: float) -> tuple[float, float]:
        """A controlled stop: ramp the last command down at the configured deceleration."""
        v, w = self._last_cmd
        if v <= 0.0:
            return 0.0, 0.0
        v_new = max(0.0, v - self.settings.safety.decel_mps2 * dt_s)
        return v_new, w * (v_new / v)

    def _tick(self, now_mono_ns: int, dt_s: float, late_s: float,
              seq: int) -> tuple[Pose2D, Twist2D]:
        """One control step: supervisor, command, SET_WHEELS, and this robot's pose and
        odometry on the bus (a leader's first, a follower's last). Returns the pose and twist
        it used (the status reports them)."""
        link = self._link
        leader, follower = self.leader, self.follower
        assert leader is not None and follower is not None
        st = link.status
        # A board reset (new HELLO, or its clock going back) is re-armed by the driver, but the
        # board dropped its motors and its state: the supervisor treats it as a fault.
        resets = link.stats.board_resets
        board_reset = resets != self._board_resets_seen
        self._board_resets_seen = resets
        pose, twist, odo = self._own_pose()
        stamp_ns = self._stamp_ns()
        with self._lock:
            pose_known = self._start_pose is not None
            moved = self._resumed_moved or (
                abs(odo.left_m) + abs(odo.right_m) - self._moved_base_m > MOVED_M)

        leading = self.role is Role.LEADER
        if leading and pose_known:
            # Nothing waits on a leader's tick but its followers, and this pose is their input:
            # out at once. A follower publishes after its SET_WHEELS (below).
            self._publish_pose(pose, twist, odo, seq, stamp_ns=stamp_ns)
        pred_age = None if leading else follower.predecessor_age_s(now_mono_ns)
        planner_age = leader.command_age_s(now_mono_ns) if leading else None
        start_allowed = not (leading and leader.waiting_to_start) or self._column_present()
        # Never drive from a guess: a robot that does not know where it stands waits.
        start_allowed = start_allowed and pose_known
        if self.supervisor.recovering:
            # Back from a stall or a trip: start only on a board state reported since then.
            age_s = st.last_telemetry_age_s
            start_allowed = start_allowed and age_s is not None and (
                age_s < (now_mono_ns - self._recovered_mono_ns) * 1e-9)
        column_age_s = self._column_age_s(now_mono_ns) if leading else None
        with self._lock:
            out = self.supervisor.step(SafetyInputs(
                arduino_ok=bool(st.connected), loop_late_s=late_s, arduino_reset=board_reset,
                predecessor_age_s=pred_age, planner_age_s=planner_age,
                scan_age_s=leader.scan_age_s(now_mono_ns) if leading else None,
                start_allowed=start_allowed,
                board_tripped=bool(st.connected and st.watchdog_tripped),
                column_age_s=column_age_s,
            ))
        self._faults = out.faults
        if out.state is not self._logged_state:
            # Every change of state in the log, with what is wrong: a HOLD or FAULT in a run's
            # log then says why, long after the status stream is gone.
            was = "" if self._logged_state is None else f"{self._logged_state.value} -> "
            log.log(logging.WARNING if out.state in _STOP_STATES else logging.INFO,
                    "state %s%s%s", was, out.state.value,
                    f" ({', '.join(out.faults)})" if out.faults else "")
            self._logged_state = out.state
            recoveries = self.supervisor.stall_recoveries
            if recoveries != self._stall_recoveries_logged:
                self._stall_recoveries_logged = recoveries
                self._recovered_mono_ns = now_mono_ns
                log.warning("commands reached the board late (a stall of this process or of the "
                            "serial link): stopped, going on by itself (%d so far; another "
                            "within %.0f s latches HOLD)", recoveries, STALL_REPEAT_S)
        if leading and leader.obstacle_blocked:
            self._faults += ("obstacle:ahead",)
        if not pose_known:
            self._faults += (POSE_UNKNOWN,)
        if leading and out.state is RobotState.RUNNING:
            leader.start_course(now_mono_ns * 1e-9)

        reference = None
        if out.estop:
            if not self._estop_sent:
                link.estop()
                self._estop_sent = True
            v, w = 0.0, 0.0
        elif out.state in (RobotState.RUNNING, RobotState.DEGRADED):
            if leading:
                v, w = leader.command(pose, now_mono_ns=now_mono_ns)
            else:
                v, w = follower.command(pose, twist,
                                        extra_gap_m=out.extra_gap_m + self._gap_margin_m,
                                        now_mono_ns=now_mono_ns)
                reference = follower.reference
            # Scale the turn rate with the speed: the path's curvature is kept, and a scale of 0
            # leaves the wheels at exactly zero rather than turning on the spot.
            v *= out.speed_scale
            w *= out.speed_scale
        elif out.state is RobotState.FAULT or st.watchdog_tripped:
            # The board has already stopped the motors (link lost, board reset, or its watchdog
            # after a stall): a braking ramp would only drive a re-armed board again.
            v, w = 0.0, 0.0
            follower.reset_guard()
        else:
            v, w = self._stopping(dt_s)
            follower.reset_guard(v, w)
        self._last_cmd = (v, w)
        if (st.connected and st.watchdog_tripped and not st.estop_latched
                and out.state in _REARM_STATES):
            self._rearm(now_mono_ns, out.state)
        sent = False
        if st.connected and not out.estop:
            try:
                link.set_velocity(v, w, ttl_ms=self.settings.safety.cmd_ttl_ms)
                sent = True
            except ConvoyError as exc:
                log.debug("SET_WHEELS not sent: %s", exc)
        if pose_known and self._pose_store is not None:
            # With the command the board drives on with should this process die now: until
            # its watchdog (the ttl), then braking (as far as the ttl's distance plus
            # v²/2a, so half of v/a more at that speed).
            coast_s = self.settings.safety.cmd_ttl_ms * 1e-3 + abs(v) / (
                2.0 * self.settings.geometry.max_accel_mps2)
            self._pose_store.offer(pose.x_m, pose.y_m, pose.yaw_rad, moved=moved,
                                   v_mps=v if sent else 0.0, omega_radps=w if sent else 0.0,
                                   coast_s=coast_s if sent else 0.0)
        if not leading and pose_known:
            # After the wheels are commanded, so a predecessor pose's arrival → SET_WHEELS
            # path does not wait for two encodes and two puts; the stamp is still the time the
            # pose was read.
            self._publish_pose(pose, twist, odo, seq, stamp_ns=stamp_ns, reference=reference)
        return pose, twist

    def _rearm(self, now_mono_ns: int, state: RobotState) -> None:
        """Arm a board whose motor watchdog tripped while the robot stands (READY, or HOLD;
        a trip while driving leads to one of them first): its setpoints are zero, so arming
        never restarts motion by itself; out of HOLD only the operator's resume does. At most
        every 0.5 s; the telemetry shows when it took."""
        if now_mono_ns < self._rearm_after_ns:
            return
        self._rearm_after_ns = now_mono_ns + 500_000_000
        log.warning("the board's motor watchdog tripped (commands arrived late); arming it "
                    "again in %s", state.value)
        try:
            self._link.request_arm()
        except ConvoyError as exc:
            log.warning("re-arm failed: %s", exc)

    def _publish_status(self, now_mono_ns: int, pose: Pose2D, twist: Twist2D) -> None:
        """Publish RobotStatus with the ``pose`` and ``twist`` of the tick just run."""
        assert self._bus is not None and self.follower is not None
        st = self._link.status
        ages: dict[str, float] = {}
        if st.last_telemetry_age_s is not None:
            ages["arduino"] = round(st.last_telemetry_age_s, 3)
        leading = self.role is Role.LEADER
        if not leading:
            age = self.follower.predecessor_age_s(now_mono_ns)
            if math.isfinite(age):
                ages["predecessor"] = round(age, 3)
        elif self.leader is not None:
            cmd_age = self.leader.command_age_s(now_mono_ns)
            if cmd_age is not None and math.isfinite(cmd_age):
                ages["cmd"] = round(cmd_age, 3)
        with self._lock:
            topo = self._topology
            state = self.supervisor.state
        rejected = {f"bus:{k}": v for k, v in self._bus.stats.snapshot().items()}
        for reason, count in self._link.stats.rejected.items():
            rejected[f"serial:{reason}"] = count
        if len(rejected) > _STATUS_REJECTED_MAX:
            # The status holds so many labels (one per subject, reason and field): the largest
            # counts by name, the rest together.
            ranked = sorted(rejected.items(), key=lambda kv: kv[1], reverse=True)
            rejected = dict(ranked[:_STATUS_REJECTED_MAX - 1])
            rejected["other"] = sum(count for _, count in ranked[_STATUS_REJECTED_MAX - 1:])
        found = topo.locate(self.robot_id) if topo is not None else None
        gap = None if leading else self.follower.gap_m
        self._status_seq += 1
        self._bus.publish(self._key("status"), RobotStatus(
            robot_id=self.robot_id, role=self.role, state=state,
            index=found[1] if found else -1,
            predecessor=None if leading else self.follower.predecessor,
            convoy_id=found[0].convoy_id if found else "",
            topology_version=topo.version if topo else 0,
            faults=self._faults, link_ages_s=ages, rejected=rejected, pose=pose,
            v_mps=twist.v_mps, gap_m=gap if gap is not None and math.isfinite(gap) else None,
            controller="" if leading else self.settings.control.controller,
            recoveries=self.supervisor.stall_recoveries,
            course_s=self.leader.course_time_s if leading and self.leader is not None else None,
            seq=self._status_seq % 2**32, sender=self.robot_id, stamp_ns=self._stamp_ns(),
        ))

    def run(self, stop: threading.Event) -> int:
        """Run until ``stop`` is set. Returns the process exit code."""
        self._stop = stop
        self._decide_start()
        try:
            self._open()
            self._declare()
        except ConvoyError as exc:
            self._shutdown()
            if stop.is_set():
                # A signal while waiting for the router is a stop, not a failure.
                log.info("stopped before the start completed: %s", exc)
                return EXIT_OK
            log.error("%s", exc)
            return EXIT_RUNTIME
        period_s = 1.0 / self.settings.publish.pose_rate_hz
        status_period_s = 1.0 / self.settings.publish.status_rate_hz
        log.info("%s %s up (fleet %s, serial %s)", self.role.value, self.robot_id, self.fleet,
                 self.settings.serial.port)
        # A follower's ticks are driven by its predecessor's poses, which arrive once a period
        # with some jitter: a fallback due exactly one period after the last tick would often
        # fire just before a slightly late pose and tick twice for it. The slack stays far
        # below the SET_WHEELS ttl and the loop-stall bound, so the safety chain still runs.
        follow_slack_s = min(0.5 * period_s, FALLBACK_SLACK_MAX_S)
        follower = self.follower
        assert follower is not None
        wake = self._wake
        monotonic = time.monotonic
        assert self._bus is not None
        # Declared once here: building and checking both keys on every tick costs more than
        # publishing on them.
        self._pose_pubs: tuple[Publisher, Publisher] = (
            self._bus.publisher(self._key("pose")), self._bus.publisher(self._key("odom")))
        seq = 0
        last_ns = time.monotonic_ns()
        next_status_s = 0.0
        try:
            while not stop.is_set():
                # Followers are driven by arrivals of the predecessor's pose (lowest latency);
                # the period (plus the slack) is the fallback tick that keeps the safety chain
                # running.
                driven = self.role is Role.FOLLOWER and follower.predecessor is not None
                deadline = last_ns * 1e-9 + period_s + (follow_slack_s if driven else 0.0)
                with wake:
                    while not self._new_pose and not stop.is_set() and self._crash is None:
                        remaining = deadline - monotonic()
                        if remaining <= 0:
                            break
                        wake.wait(remaining)
                    self._new_pose = False
                if self._crash is not None:
                    break
                now_ns = time.monotonic_ns()
                dt_s = (now_ns - last_ns) * 1e-9
                # Against the period, not the deadline: the slack never hides a stall.
                late_s = max(0.0, dt_s - period_s)
                last_ns = now_ns
                pose, twist = self._tick(now_ns, dt_s, late_s, seq)
                seq = (seq + 1) % 2**32
                if now_ns * 1e-9 >= next_status_s:
                    self._publish_status(now_ns, pose, twist)
                    next_status_s = now_ns * 1e-9 + status_period_s
        except Exception as exc:
            self._crashed("control tick", exc)
        if self._crash is not None:
            where, error = self._crash
            self._stop_dead(where, error)
            return EXIT_RUNTIME if isinstance(error, ConvoyError) else EXIT_CRASH
        self._shutdown()
        return EXIT_OK

    def _stop_dead(self, where: str, exc: BaseException) -> None:
        """The loop is dead: ESTOP to the board, the traceback to the log, FAULT on the bus
        once, then the normal shutdown. Each step is best effort: the next must still run."""
        if isinstance(exc, ConvoyError):
            log.error("fatal in %s: %s", where, exc)
        else:
            log.critical("%s raised; the motors are stopped and the agent exits for a restart",
                         where, exc_info=exc)
        try:
            self._link.estop()
        except Exception as stop_exc:
            log.error("ESTOP to the board failed: %s", stop_exc)
        if self._bus is not None:
            try:
                self._bus.publish(self._key("status"), RobotStatus(
                    robot_id=self.robot_id, role=self.role, state=RobotState.FAULT,
                    faults=(f"crashed:{type(exc).__name__}", f"in:{where}"[:200]),
                    seq=(self._status_seq + 1) % 2**32, sender=self.robot_id,
                    stamp_ns=self._stamp_ns()))
            except Exception as pub_exc:
                log.error("FAULT status not published: %s", pub_exc)
        self._shutdown()

    def _shutdown(self) -> None:
        """Motors first, then the stored pose, the bus and the port."""
        try:
            self._link.stop()
        except ConvoyError as exc:
            log.debug("stop on shutdown: %s", exc)
        self._store_final_pose()
        self._link.close()
        if self._pose_store is not None:
            self._pose_store.stop()
        if self.leader is not None:
            self.leader.close()
        if self.follower is not None:
            self.follower.close()
        if self.camera is not None:
            self.camera.stop()
        if self._bus is not None:
            self._bus.close()
        log.info("%s stopped", self.robot_id)

    def _store_final_pose(self) -> None:
        """Hand the pose at the motors' stop to the store (with the pose known): once the
        wheels stand (at most :data:`STOP_WAIT_S` after the stop command), so the braking
        distance is in it."""
        if self._pose_store is None:
            return
        try:
            deadline = time.monotonic() + STOP_WAIT_S
            while abs(self._link.odometry.v_mps) > 1e-3 and time.monotonic() < deadline:
                time.sleep(0.02)
            pose, _, odo = self._own_pose()
            with self._lock:
                known = self._start_pose is not None
                moved = self._resumed_moved or (
                abs(odo.left_m) + abs(odo.right_m) - self._moved_base_m > MOVED_M)
        except Exception as exc:
            log.error("the last pose was not stored: %s", exc)
            return
        if known:
            self._pose_store.offer(pose.x_m, pose.y_m, pose.yaw_rad, moved=moved)

    def metrics(self) -> dict[str, Any]:
        """Latency samples collected while running (for ``convoy bench agent``)."""
        return {
            "pose_to_wheels_ms": list(self.latency.pose_to_wheels_ms),
            "arrival_to_wheels_ms": list(self.latency.arrival_to_wheels_ms),
        }


def run_agent(config: Path | None, metrics_out: Path | None = None) -> int:
    """Load the robot's settings from ``config``, run its agent until a signal or a fatal
    error, and return the exit code (``EXIT_*``); with ``metrics_out``, write the latency
    samples there as JSON on the way out. The command of ``convoy agent`` and
    ``python -m robots.agent`` (:mod:`robots.agent_command`)."""
    try:
        settings = load_settings(AgentSettings, config)
    except ConvoyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    logging.basicConfig(level=settings.log_level, stream=sys.stderr,
                        format=f"%(asctime)s %(levelname)s {settings.robot_id}: %(message)s")
    from convoy_runtime.engine.proc import install_stop_signals

    stop = threading.Event()
    install_stop_signals(stop)
    agent = Agent(settings)
    code = agent.run(stop)
    if metrics_out is not None:
        metrics_out.write_text(json.dumps(agent.metrics()))
    if code == EXIT_CRASH:
        # A thread left wedged by the crash must not keep a dead agent's process alive.
        logging.shutdown()
        sys.stderr.flush()
        os._exit(code)
    return code


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m robots.agent``: the agent's typer command on an application
    of its own (the operator's commands are not loaded). Returns the exit code."""
    from robots.agent_command import agent_app

    try:
        agent_app(run_agent)(args=argv, prog_name="python -m robots.agent")
    except SystemExit as exc:
        if exc.code is None:
            return EXIT_OK
        return exc.code if isinstance(exc.code, int) else EXIT_CONFIG
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
