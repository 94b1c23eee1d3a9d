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

This module is the loop and its wiring; its parts are modules of their own:
:mod:`robots.agent_drivers` (the Arduino driver, the Zenoh session, the camera),
:mod:`robots.agent_bus` (live stamps only; a raising callback ends the agent),
:mod:`robots.agent_health` (the supervisor's side: states, recoveries, re-arm, braking),
:mod:`robots.agent_pose` (start pose, pose order, map-frame pose),
:mod:`robots.agent_reports` (pose, odometry, status, FAULT, history), and
:mod:`robots.agent_command` (the command line).
"""

from __future__ import annotations

import json
import logging
import math
import os
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

from convoy_runtime.engine.bus import Bus, Received
from convoy_runtime.engine.config import AgentSettings, load_settings
from convoy_runtime.engine.errors import ConvoyError
from convoy_runtime.engine.presence import watch_robots
from convoy_runtime.engine.safety import SafetyInputs
from protocols.keys import fleet_key
from protocols.messages import (
    ConvoyTopology,
    MapCorrection,
    OperatorAction,
    OperatorCommand,
    Pose2D,
    RobotState,
    Role,
    Twist2D,
)
from robots.agent_bus import AgentBus
from robots.agent_drivers import LatencyLog, arduino_link, camera, zenoh_bus
from robots.agent_health import REARM_STATES, Health
from robots.agent_pose import POSE_UNKNOWN, RobotPose
from robots.agent_reports import Reports
from robots.follower import FollowerRole
from robots.leader import LeaderRole
from robots.pose_store import POSE_PREDICTED

if TYPE_CHECKING:
    from robots.arduino import ArduinoLink, WheelOdometry
    from robots.camera import CameraStreamer
    from robots.pose_store import StartDecision

log = logging.getLogger("convoy.agent")

EXIT_OK = 0
EXIT_CONFIG = 2
EXIT_RUNTIME = 3
EXIT_CRASH = 4
"""The control tick or a bus callback raised: the board was sent ESTOP, FAULT was published
once and the process exits, so that systemd restarts it (``docs/safety.md``, a dead loop)."""

FALLBACK_SLACK_MAX_S = 0.025
"""Longest wait past the period for a follower's next predecessor pose before the loop ticks
on its own (s); at most half the period."""

STOP_WAIT_S = 0.5
"""On its way out the agent waits this long at most for the wheels to stand before it stores
its last pose."""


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
        self.health = Health(settings)
        self.supervisor = self.health.supervisor
        self.robot_pose = RobotPose(settings)
        self.reports = Reports(settings)
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._new_pose = False
        self._topology: ConvoyTopology | None = None
        self._map_from_odom = Pose2D()
        self._present: set[str] = set()
        self._column_seen_mono_ns: int | None = None
        self._faults: tuple[str, ...] = ()
        self.leader: LeaderRole | None = None
        self.follower: FollowerRole | None = None
        self.camera: CameraStreamer | None = None
        self._stop = threading.Event()
        self._crash: tuple[str, BaseException] | None = None
        self._crash_lock = threading.Lock()

    @property
    def start_decision(self) -> StartDecision | None:
        """Where this robot started from (None without ``[state] dir``)."""
        return self.robot_pose.decision

    # -- wiring ---------------------------------------------------------------------------

    def _open(self) -> None:
        settings = self.settings
        # The Arduino first: a missing device is reported at once, while the router may
        # legitimately come up later (the bus waits for it).
        self._link.open()
        if self._bus is None:
            self._bus = zenoh_bus(settings, self._stop)
        self.reports.open(self._bus)
        roles_bus = cast(Bus, AgentBus(self._bus, self._crashed))
        self.leader = LeaderRole(settings, roles_bus, link=self._link)
        self.follower = FollowerRole(settings, roles_bus, self._on_pred_pose)
        self.leader.open()
        self.camera = camera(settings, self._bus, self.reports.stamp_ns)
        roles_bus.declare_token(self.reports.key("alive"))
        roles_bus.subscribe(fleet_key(self.fleet, "topology"), ConvoyTopology,
                            self._on_topology)
        roles_bus.subscribe(fleet_key(self.fleet, "operator"), OperatorCommand,
                            self._on_operator)
        roles_bus.subscribe(self.reports.key("correction"), MapCorrection, self._on_correction)
        roles_bus.serve(self.reports.key("history"), self.reports.history)
        watch_robots(roles_bus, self.fleet, self._on_presence)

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

    def _on_presence(self, robot: str, alive: bool) -> None:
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
        if not self.health.operator(cmd):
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

    # -- where the robot stands ---------------------------------------------------------------

    def _set_pose(self, cmd: OperatorCommand) -> None:
        """An operator's ``pose`` order: from now on the robot stands at ``cmd.pose`` (or at
        its configured initial pose). Only a standing robot takes it."""
        ip = self.settings.initial_pose
        given = cmd.pose or Pose2D(x_m=ip.x_m, y_m=ip.y_m, yaw_rad=ip.yaw_rad)
        if len(cmd.targets) != 1:
            log.warning("a pose order must name exactly one robot (got %s): ignored",
                        list(cmd.targets) or "all")
            return
        state = self.health.state
        if state in (RobotState.RUNNING, RobotState.DEGRADED):
            log.warning("pose order ignored: the robot is %s (hold it first)", state.value)
            return
        self.robot_pose.set(given, self._link.odometry, self._correction(time.monotonic_ns()))
        log.warning("pose set by the operator: (%.3f, %.3f, %.3f)%s", given.x_m, given.y_m,
                    given.yaw_rad, "" if cmd.pose else " (the configured initial pose)")

    def _correction(self, now_mono_ns: int) -> Pose2D:
        if self.leader is not None:
            return self.leader.map_from_odom(now_mono_ns)
        with self._lock:
            return self._map_from_odom

    def _own_pose(self) -> tuple[Pose2D, Twist2D, WheelOdometry]:
        """This robot's map-frame pose and twist, and its odometry (with the pose unknown,
        the pose is the odometry's own, which is never published)."""
        odo = self._link.odometry
        pose = self.robot_pose.in_map(odo, self._correction(time.monotonic_ns()))
        return pose, Twist2D(v_mps=odo.v_mps, omega_radps=odo.omega_radps), odo

    # -- control loop -----------------------------------------------------------------------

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

    def _tick(self, now_mono_ns: int, dt_s: float, late_s: float,
              seq: int) -> tuple[Pose2D, Twist2D]:
        """One control step: supervisor, command, SET_WHEELS, and this robot's pose and
        odometry on the bus (a leader's first, a follower's last). Returns the pose and twist
        it used (the status reports them)."""
        link = self._link
        leader, follower = self.leader, self.follower
        assert leader is not None and follower is not None
        health = self.health
        st = link.status
        board_reset = health.board_reset(link.board_resets)
        pose, twist, odo = self._own_pose()
        stamp_ns = self.reports.stamp_ns()
        pose_known, moved = self.robot_pose.known_and_moved(odo)

        leading = self.role is Role.LEADER
        if leading and pose_known:
            # Nothing waits on a leader's tick but its followers, and this pose is their input:
            # out at once. A follower publishes after its SET_WHEELS (below).
            self.reports.pose(pose, twist, odo, seq, stamp_ns=stamp_ns)
        pred_age = None if leading else follower.predecessor_age_s(now_mono_ns)
        planner_age = leader.command_age_s(now_mono_ns) if leading else None
        start_allowed = not (leading and leader.waiting_to_start) or self._column_present()
        # Never drive from a guess: a robot that does not know where it stands waits.
        start_allowed = (start_allowed and pose_known
                         and health.fresh_after_recovery(st.last_telemetry_age_s, now_mono_ns))
        column_age_s = self._column_age_s(now_mono_ns) if leading else None
        out = health.step(SafetyInputs(
            arduino_ok=bool(st.connected), loop_late_s=late_s, arduino_reset=board_reset,
            predecessor_age_s=pred_age, planner_age_s=planner_age,
            scan_age_s=leader.scan_age_s(now_mono_ns) if leading else None,
            start_allowed=start_allowed,
            board_tripped=bool(st.connected and st.watchdog_tripped),
            column_age_s=column_age_s,
        ), now_mono_ns)
        self._faults = out.faults
        if leading and leader.obstacle_blocked:
            self._faults += ("obstacle:ahead",)
        if not pose_known:
            self._faults += (POSE_UNKNOWN,)
        elif self.robot_pose.gap_margin_m > 0.0:
            # A prediction: the robot behind keeps more gap to it too (robots/follower.py).
            self._faults += (POSE_PREDICTED,)
        if leading and out.state is RobotState.RUNNING:
            leader.start_course(now_mono_ns * 1e-9)

        law_ran = False
        if out.estop:
            health.estop_once(link)
            v, w = 0.0, 0.0
        elif out.state in (RobotState.RUNNING, RobotState.DEGRADED):
            if leading:
                v, w = leader.command(pose, now_mono_ns=now_mono_ns)
            else:
                extra_gap_m = out.extra_gap_m + self.robot_pose.gap_margin_m
                v, w = follower.command(pose, twist, extra_gap_m=extra_gap_m,
                                        now_mono_ns=now_mono_ns)
                law_ran = True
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
            v, w = health.stopping(dt_s)
            follower.reset_guard(v, w)
        health.last_cmd = (v, w)
        if (st.connected and st.watchdog_tripped and not st.estop_latched
                and out.state in REARM_STATES):
            health.rearm(link, now_mono_ns, out.state)
        sent = False
        if st.connected and not out.estop:
            try:
                link.set_velocity(v, w, ttl_ms=self.settings.safety.cmd_ttl_ms)
                sent = True
            except ConvoyError as exc:
                log.debug("SET_WHEELS not sent: %s", exc)
        if pose_known:
            # With the command the board drives on with should this process die now: until
            # its watchdog (the ttl), then braking (as far as the ttl's distance plus
            # v²/2a, so half of v/a more at that speed).
            coast_s = self.settings.safety.cmd_ttl_ms * 1e-3 + abs(v) / (
                2.0 * self.settings.geometry.max_accel_mps2)
            self.robot_pose.offer(pose, moved=moved, v_mps=v if sent else 0.0,
                                  omega_radps=w if sent else 0.0,
                                  coast_s=coast_s if sent else 0.0)
        if not leading and pose_known:
            # After the wheels are commanded, so a predecessor pose's arrival → SET_WHEELS
            # path does not wait for two encodes and two puts; the stamp is still the time the
            # pose was read. The law's point is made a message here too, after the wheels.
            self.reports.pose(pose, twist, odo, seq, stamp_ns=stamp_ns,
                              reference=follower.reference if law_ran else None)
        return pose, twist

    def _publish_status(self, now_mono_ns: int, pose: Pose2D, twist: Twist2D) -> None:
        """Publish RobotStatus with the ``pose`` and ``twist`` of the tick just run."""
        assert self.leader is not None and self.follower is not None
        with self._lock:
            topology = self._topology
        with self.health.lock:
            state = self.supervisor.state
            recoveries = self.supervisor.stall_recoveries
        self.reports.status(now_mono_ns, pose, twist, role=self.role, state=state,
                            topology=topology, faults=self._faults, recoveries=recoveries,
                            link=self._link, leader=self.leader, follower=self.follower)

    def run(self, stop: threading.Event) -> int:
        """Run until ``stop`` is set. Returns the process exit code."""
        self._stop = stop
        self.robot_pose.decide_start()
        try:
            self._open()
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
                self.reports.fault(self._bus, self.role, where, exc)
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
        self.robot_pose.close()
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
        if self.robot_pose.store is None:
            return
        try:
            deadline = time.monotonic() + STOP_WAIT_S
            while abs(self._link.odometry.v_mps) > 1e-3 and time.monotonic() < deadline:
                time.sleep(0.02)
            pose, _, odo = self._own_pose()
            known, moved = self.robot_pose.known_and_moved(odo)
        except Exception as exc:
            log.error("the last pose was not stored: %s", exc)
            return
        if known:
            self.robot_pose.offer(pose, moved=moved)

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
