"""The robot agent: ``convoy agent --config r1.toml`` (or ``python -m robots.agent``).

One process per robot. It opens the Arduino (any pyserial URL), joins the Zenoh network,
declares its presence, and runs one control loop:

- every robot publishes its pose estimate and odometry (``pose_rate_hz``), its status and a
  liveliness token, and answers history queries for late-joining followers;
- the **leader** drives a scripted course, or velocity commands from the bus;
- a **follower** finds its predecessor in the convoy topology on the bus (so the order can
  change while running), keeps its predecessor's pose history, takes the reference at ``t - T``
  on the predecessor's own time line (:mod:`convoy_runtime.clock`), applies the configured
  control law under the distance guard, and sends SET_WHEELS with a short ttl.

The safety supervisor (:mod:`convoy_runtime.safety`) decides every tick whether the robot
may move. On SIGINT/SIGTERM the motors are commanded to stop first, then everything closes.
Robot side: nothing here imports numpy.
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import math
import sys
import threading
import time
from pathlib import Path
from typing import Any

from convoy_runtime.bus import Bus, Received, Subscription
from convoy_runtime.clock import ClockMap
from convoy_runtime.config import AgentSettings, load_settings
from convoy_runtime.errors import ConvoyError
from convoy_runtime.safety import SafetyInputs, SafetyLimits, SafetyOutput, SafetySupervisor
from protocols.keys import fleet_key, robot_key
from protocols.messages import (
    ConvoyTopology,
    MapCorrection,
    Odometry,
    OperatorAction,
    OperatorCommand,
    Pose2D,
    PoseEstimate,
    RobotState,
    RobotStatus,
    Role,
    Twist2D,
    VelocityCommand,
    wrap_angle,
)

log = logging.getLogger("convoy.agent")

EXIT_OK = 0
EXIT_CONFIG = 2
EXIT_RUNTIME = 3


def compose(base: Pose2D, rel_x: float, rel_y: float, rel_yaw: float) -> tuple[float, float, float]:
    """``base ∘ (rel_x, rel_y, rel_yaw)``: a pose given in ``base``'s frame, in the outer frame."""
    c, s = math.cos(base.yaw_rad), math.sin(base.yaw_rad)
    return (base.x_m + c * rel_x - s * rel_y, base.y_m + s * rel_x + c * rel_y,
            wrap_angle(base.yaw_rad + rel_yaw))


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


class Agent:
    """One robot's agent. ``run(stop)`` blocks until ``stop`` is set or a fatal error.

    Args:
        settings: the robot's configuration.
        bus: an open bus (tests pass a MemoryBus); by default a Zenoh session is opened.
        link: an Arduino driver with the :class:`robots.arduino.ArduinoLink` interface; by
            default one is opened on ``settings.serial.port``.
    """

    def __init__(self, settings: AgentSettings, *, bus: Bus | None = None,
                 link: Any | None = None) -> None:
        self.s = settings
        self.robot_id = settings.robot_id
        self.fleet = settings.fleet
        self.role = Role(settings.role)
        self._bus = bus
        self._link = link
        self.latency = LatencyLog()
        self.supervisor = SafetySupervisor(SafetyLimits(
            predecessor_degraded_s=settings.safety.predecessor_degraded_s,
            predecessor_hold_s=settings.safety.predecessor_hold_s,
            planner_silent_s=settings.safety.planner_silent_s,
            scan_stale_s=settings.safety.scan_stale_s,
            loop_stall_s=settings.safety.loop_stall_s,
        ))
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._new_pose = False
        self._topology: ConvoyTopology | None = None
        self._predecessor: str | None = None
        self._pred_sub: Subscription | None = None
        self._pred_clock = ClockMap()
        self._pred_last_mono_ns: int | None = None
        self._pred_latest: PoseEstimate | None = None
        self._controller: Any = None
        self._map_from_odom = Pose2D()
        self._cmd: tuple[VelocityCommand, int] | None = None  # (command, expiry mono ns)
        self._cmd_last_mono_ns: int | None = None
        self._own_history: collections.deque[PoseEstimate] = collections.deque(
            maxlen=max(10, int(settings.control.history_s * settings.publish.pose_rate_hz))
        )
        self._course: Any = None
        self._course_start_mono_s: float | None = None
        self._present: set[str] = set()
        self._last_cmd = (0.0, 0.0)
        self._gap_m: float | None = None
        self._faults: tuple[str, ...] = ()
        self._estop_sent = False
        self._status_seq = 0
        self._stop_event: threading.Event | None = None

    # -- wiring ---------------------------------------------------------------------------

    def _key(self, subject: str) -> str:
        return robot_key(self.fleet, self.robot_id, subject)

    def _open(self) -> None:
        s = self.s
        if self._bus is None:
            from convoy_runtime.bus.zenoh_bus import ZenohBus

            self._bus = ZenohBus(s.zenoh, node_id=self.robot_id)
        if self._link is None:
            from robots.arduino import ArduinoLink

            self._link = ArduinoLink(
                s.serial.port,
                wheel_radius_m=s.geometry.wheel_radius_m,
                wheel_base_m=s.geometry.wheel_base_m,
                ticks_per_rev=s.geometry.ticks_per_rev,
                baudrate=s.serial.baudrate,
                hello_timeout_s=s.serial.hello_timeout_s,
                watchdog_ms=s.safety.cmd_ttl_ms,
                on_frame_sent=self._on_frame_sent,
            )
        self._link.open()
        if self.role is Role.FOLLOWER:
            self._controller = self._make_controller()
        elif s.leader.source == "course":
            from convoy_runtime.course import load_course

            self._course = load_course(s.leader.course)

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

    def _declare(self) -> None:
        bus = self._bus
        assert bus is not None
        bus.declare_token(self._key("alive"))
        bus.subscribe(fleet_key(self.fleet, "topology"), ConvoyTopology, self._on_topology)
        bus.subscribe(fleet_key(self.fleet, "operator"), OperatorCommand, self._on_operator)
        bus.subscribe(self._key("cmd"), VelocityCommand, self._on_cmd)
        bus.subscribe(self._key("correction"), MapCorrection, self._on_correction)
        bus.serve(self._key("history"), self._on_history_query)
        bus.watch_presence(f"convoy/@v1/{self.fleet}/*/alive", self._on_presence)

    # -- callbacks (transport threads: keep short) -------------------------------------------

    def _on_frame_sent(self, frame_type: Any, seq: int, t_ns: int) -> None:
        if getattr(frame_type, "name", str(frame_type)) == "SET_WHEELS":
            self.latency.frame_sent(time.time_ns())

    def _on_presence(self, key: str, alive: bool) -> None:
        robot = key.split("/")[3]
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
            new_pred = topo.predecessor_of(self.robot_id)
            changed = new_pred != self._predecessor and self.role is Role.FOLLOWER
        if changed:
            self._retarget(new_pred)

    def _retarget(self, predecessor: str | None) -> None:
        log.info("following %s", predecessor or "nobody")
        if self._pred_sub is not None:
            self._pred_sub.close()
            self._pred_sub = None
        with self._lock:
            self._predecessor = predecessor
            self._pred_clock.reset()
            self._pred_last_mono_ns = None
            self._pred_latest = None
            if self._controller is not None:
                self._controller = self._make_controller()
        if predecessor is None or self._bus is None:
            return
        self._pred_sub = self._bus.subscribe(
            robot_key(self.fleet, predecessor, "pose"), PoseEstimate, self._on_pred_pose
        )
        threading.Thread(target=self._backfill, args=(predecessor,), name="backfill",
                         daemon=True).start()

    def _backfill(self, predecessor: str) -> None:
        """Join late: fill the history from the predecessor's queryable."""
        assert self._bus is not None
        selector = robot_key(self.fleet, predecessor, "history") + \
            f"?seconds={self.s.control.delay_s * 3 + 5:.1f}"
        try:
            samples = self._bus.query(selector, PoseEstimate, timeout_s=2.0)
        except ConvoyError as exc:
            log.warning("history query to %s failed: %s", predecessor, exc)
            return
        with self._lock:
            if self._predecessor != predecessor or self._controller is None:
                return
            for msg in samples:
                self._add_pred_sample(msg)
        log.info("history of %s: %d samples", predecessor, len(samples))

    def _add_pred_sample(self, msg: PoseEstimate) -> None:
        p, tw = msg.pose, msg.twist
        self._controller.history.add(msg.stamp_ns * 1e-9, p.x_m, p.y_m, p.yaw_rad,
                                     tw.v_mps, tw.omega_radps)

    def _on_pred_pose(self, rec: Received[PoseEstimate]) -> None:
        msg = rec.msg
        with self._wake:
            if msg.sender and msg.sender != self._predecessor:
                return
            self._pred_clock.observe(msg.stamp_ns, rec.recv_mono_ns)
            self._pred_last_mono_ns = rec.recv_mono_ns
            self._pred_latest = msg
            if self._controller is not None:
                self._add_pred_sample(msg)
            self.latency.pending = (msg.stamp_ns, rec.recv_ns)
            self._new_pose = True
            self._wake.notify()

    def _on_operator(self, rec: Received[OperatorCommand]) -> None:
        cmd = rec.msg
        if not cmd.applies_to(self.robot_id):
            return
        with self._lock:
            if cmd.action is OperatorAction.ESTOP:
                self.supervisor.estop(cmd.reason or "operator estop")
            elif cmd.action is OperatorAction.HOLD:
                self.supervisor.hold(cmd.reason or "operator hold")
            elif cmd.action is OperatorAction.RESUME and self.supervisor.resume():
                self._estop_sent = False
                if self._controller is not None:
                    self._controller.guard.reset()
        log.warning("operator %s (%s)", cmd.action.value, cmd.reason or "no reason given")
        if cmd.action is OperatorAction.ESTOP and self._link is not None:
            self._link.estop()
        elif cmd.action is OperatorAction.RESUME and self._link is not None:
            try:
                self._link.arm()
            except ConvoyError as exc:
                log.warning("re-arm after resume failed: %s", exc)

    def _on_cmd(self, rec: Received[VelocityCommand]) -> None:
        ttl_ns = min(rec.msg.ttl_ms, self.s.safety.cmd_ttl_ms) * 1_000_000
        with self._lock:
            self._cmd = (rec.msg, rec.recv_mono_ns + ttl_ns)
            self._cmd_last_mono_ns = rec.recv_mono_ns

    def _on_correction(self, rec: Received[MapCorrection]) -> None:
        with self._lock:
            self._map_from_odom = rec.msg.map_from_odom

    def _on_history_query(self, key: str, params: dict[str, str]) -> list[tuple[str, PoseEstimate]]:
        try:
            seconds = float(params.get("seconds", "30"))
        except ValueError:
            seconds = 30.0
        cutoff = time.time_ns() - int(seconds * 1e9)
        with self._lock:
            samples = [m for m in self._own_history if m.stamp_ns >= cutoff]
        return [(key, m) for m in samples]

    # -- control loop -----------------------------------------------------------------------

    def _own_pose(self) -> tuple[Pose2D, Twist2D, Any]:
        odo = self._link.odometry
        ip = self.s.initial_pose
        start = Pose2D(x_m=ip.x_m, y_m=ip.y_m, yaw_rad=ip.yaw_rad)
        x, y, yaw = compose(start, odo.x_m, odo.y_m, odo.yaw_rad)
        if self.role is Role.LEADER:
            x, y, yaw = compose(self._map_from_odom, x, y, yaw)
        return Pose2D(x_m=x, y_m=y, yaw_rad=yaw), Twist2D(v_mps=odo.v_mps,
                                                          omega_radps=odo.omega_radps), odo

    def _publish_pose(self, pose: Pose2D, twist: Twist2D, odo: Any, seq: int) -> None:
        assert self._bus is not None
        # Odometry error grows with distance: 1 % of it as σ, plus a floor.
        dist = abs(odo.left_m) + abs(odo.right_m)
        var_xy = (0.005 + 0.005 * dist) ** 2
        var_yaw = (0.01 + 0.01 * dist) ** 2
        msg = PoseEstimate(
            pose=pose, twist=twist, seq=seq, sender=self.robot_id,
            covariance=(var_xy, 0.0, 0.0, 0.0, var_xy, 0.0, 0.0, 0.0, var_yaw),
        )
        self._bus.publish(self._key("pose"), msg)
        self._bus.publish(self._key("odom"), Odometry(
            pose=Pose2D(x_m=odo.x_m, y_m=odo.y_m, yaw_rad=odo.yaw_rad), twist=twist,
            left_m=odo.left_m, right_m=odo.right_m, seq=seq, sender=self.robot_id,
            stamp_ns=msg.stamp_ns,
        ))
        with self._lock:
            self._own_history.append(msg)

    def _leader_command(self, now_mono_s: float) -> tuple[float, float, float | None]:
        """(v, ω, planner age) for the leader this tick."""
        if self.s.leader.source == "course":
            if self._course_start_mono_s is None:
                return 0.0, 0.0, None
            v, w = self._course.command_at(now_mono_s - self._course_start_mono_s)
            return v, w, None
        now_ns = int(now_mono_s * 1e9)
        with self._lock:
            cmd = self._cmd
            last = self._cmd_last_mono_ns
        age = None if last is None else (now_ns - last) * 1e-9
        if cmd is None or now_ns > cmd[1]:
            return 0.0, 0.0, age if age is not None else math.inf
        return cmd[0].v_mps, cmd[0].omega_radps, age

    def _course_may_start(self) -> bool:
        """The leader starts its course once every robot of its column is present."""
        with self._lock:
            topo = self._topology
            present = set(self._present)
        if topo is None:
            return False
        found = topo.locate(self.robot_id)
        return found is not None and set(found[0].robots) <= present

    def _follower_command(self, pose: Pose2D, twist: Twist2D, out: SafetyOutput,
                          now_mono_ns: int) -> tuple[float, float]:
        from convoy_runtime.control import FollowerInputs

        with self._lock:
            t_pred = self._pred_clock.to_remote_s(now_mono_ns)
            latest = self._pred_latest
            ctrl = self._controller
        if t_pred is None or latest is None or ctrl is None:
            self._gap_m = None
            return 0.0, 0.0
        dx = latest.pose.x_m - pose.x_m
        dy = latest.pose.y_m - pose.y_m
        centre_m = math.hypot(dx, dy)
        self._gap_m = centre_m - 2.0 * self.s.geometry.radius_m
        ahead = dx * math.cos(pose.yaw_rad) + dy * math.sin(pose.yaw_rad) > 0.0
        gap_in = centre_m - out.extra_gap_m if ahead else None
        with self._lock:
            cmd = ctrl.step(FollowerInputs(pose.x_m, pose.y_m, pose.yaw_rad, twist.v_mps,
                                           twist.omega_radps, gap_in), t_pred)
        return cmd.v_mps, cmd.omega_radps

    def _stopping(self, dt_s: float) -> tuple[float, float]:
        """A controlled stop: ramp the last command down at the configured deceleration."""
        v, w = self._last_cmd
        if v <= 0.0:
            return 0.0, 0.0
        v_new = max(0.0, v - self.s.safety.decel_mps2 * dt_s)
        return v_new, w * (v_new / v)

    def _tick(self, now_mono_ns: int, dt_s: float, late_s: float, seq: int) -> None:
        link = self._link
        st = link.status
        pose, twist, odo = self._own_pose()
        self._publish_pose(pose, twist, odo, seq)

        now_s = now_mono_ns * 1e-9
        pred_age = None
        planner_age = None
        if self.role is Role.FOLLOWER:
            with self._lock:
                last = self._pred_last_mono_ns
                has_pred = self._predecessor is not None
            pred_age = math.inf if last is None else (now_mono_ns - last) * 1e-9
            if not has_pred:
                pred_age = math.inf
        else:
            v_lead, w_lead, planner_age = self._leader_command(now_s)
        start_allowed = True
        if (self.role is Role.LEADER and self.s.leader.source == "course"
                and self._course_start_mono_s is None):
            start_allowed = self._course_may_start()
        with self._lock:
            out = self.supervisor.step(SafetyInputs(
                arduino_ok=bool(st.connected), loop_late_s=late_s,
                predecessor_age_s=pred_age, planner_age_s=planner_age,
                start_allowed=start_allowed,
            ))
        self._faults = out.faults
        if (self.role is Role.LEADER and self._course is not None
                and self._course_start_mono_s is None and out.state is RobotState.RUNNING):
            self._course_start_mono_s = now_s + self.s.leader.start_delay_s
            log.info("course %s starts in %.1f s", self._course.name, self.s.leader.start_delay_s)

        if out.estop:
            if not self._estop_sent:
                link.estop()
                self._estop_sent = True
            v, w = 0.0, 0.0
        elif out.state in (RobotState.RUNNING, RobotState.DEGRADED):
            if self.role is Role.FOLLOWER:
                v, w = self._follower_command(pose, twist, out, now_mono_ns)
            else:
                v, w = v_lead, w_lead
            v *= out.speed_scale
        else:
            v, w = self._stopping(dt_s)
            if self.role is Role.FOLLOWER and self._controller is not None:
                self._controller.guard.reset(v_mps=v, omega_radps=w)
        self._last_cmd = (v, w)
        if st.connected and not out.estop:
            try:
                link.set_velocity(v, w, ttl_ms=self.s.safety.cmd_ttl_ms)
            except ConvoyError as exc:
                log.debug("SET_WHEELS not sent: %s", exc)

    def _publish_status(self, now_mono_ns: int) -> None:
        assert self._bus is not None
        st = self._link.status
        ages: dict[str, float] = {}
        if st.last_telemetry_age_s is not None:
            ages["arduino"] = round(st.last_telemetry_age_s, 3)
        with self._lock:
            if self._pred_last_mono_ns is not None:
                ages["predecessor"] = round((now_mono_ns - self._pred_last_mono_ns) * 1e-9, 3)
            if self._cmd_last_mono_ns is not None:
                ages["cmd"] = round((now_mono_ns - self._cmd_last_mono_ns) * 1e-9, 3)
            topo = self._topology
            pred = self._predecessor
            state = self.supervisor.state
        rejected = {f"bus:{k}": v for k, v in self._bus.stats.snapshot().items()}
        link_stats = self._link.stats
        for reason, count in link_stats.rejected.items():
            rejected[f"serial:{reason}"] = count
        found = topo.locate(self.robot_id) if topo is not None else None
        pose, twist, _ = self._own_pose()
        gap = self._gap_m
        self._status_seq += 1
        self._bus.publish(self._key("status"), RobotStatus(
            robot_id=self.robot_id, role=self.role, state=state,
            index=found[1] if found else -1, predecessor=pred,
            convoy_id=found[0].convoy_id if found else "",
            topology_version=topo.version if topo else 0,
            faults=self._faults, link_ages_s=ages, rejected=rejected, pose=pose,
            v_mps=twist.v_mps, gap_m=gap if gap is not None and math.isfinite(gap) else None,
            controller=self.s.control.controller if self.role is Role.FOLLOWER else "",
            seq=self._status_seq % 2**32, sender=self.robot_id,
        ))

    def run(self, stop: threading.Event) -> int:
        """Run until ``stop`` is set. Returns the process exit code."""
        self._stop_event = stop
        try:
            self._open()
            self._declare()
        except ConvoyError as exc:
            log.error("%s", exc)
            self._shutdown()
            return EXIT_RUNTIME
        period_s = 1.0 / self.s.publish.pose_rate_hz
        status_period_s = 1.0 / self.s.publish.status_rate_hz
        log.info("%s %s up (fleet %s, serial %s)", self.role.value, self.robot_id, self.fleet,
                 self.s.serial.port)
        seq = 0
        last_ns = time.monotonic_ns()
        next_status_s = 0.0
        try:
            while not stop.is_set():
                # Followers are driven by arrivals of the predecessor's pose (lowest latency);
                # the period is the fallback tick that keeps the safety chain running.
                deadline = last_ns * 1e-9 + period_s
                with self._wake:
                    while not self._new_pose and not stop.is_set():
                        remaining = deadline - time.monotonic()
                        if remaining <= 0:
                            break
                        self._wake.wait(remaining)
                    self._new_pose = False
                now_ns = time.monotonic_ns()
                dt_s = (now_ns - last_ns) * 1e-9
                late_s = max(0.0, dt_s - period_s)
                last_ns = now_ns
                self._tick(now_ns, dt_s, late_s, seq)
                seq = (seq + 1) % 2**32
                if now_ns * 1e-9 >= next_status_s:
                    self._publish_status(now_ns)
                    next_status_s = now_ns * 1e-9 + status_period_s
        except ConvoyError as exc:
            log.error("fatal: %s", exc)
            self._shutdown()
            return EXIT_RUNTIME
        self._shutdown()
        return EXIT_OK

    def _shutdown(self) -> None:
        """Motors first, then the bus and the port."""
        if self._link is not None:
            try:
                self._link.stop()
            except ConvoyError as exc:
                log.debug("stop on shutdown: %s", exc)
            self._link.close()
        if self._pred_sub is not None:
            self._pred_sub.close()
        if self._bus is not None:
            self._bus.close()
        log.info("%s stopped", self.robot_id)

    def metrics(self) -> dict[str, Any]:
        """Latency samples collected while running (for ``convoy bench agent``)."""
        return {
            "pose_to_wheels_ms": list(self.latency.pose_to_wheels_ms),
            "arrival_to_wheels_ms": list(self.latency.arrival_to_wheels_ms),
        }


def build_parser() -> argparse.ArgumentParser:
    """The agent's command line."""
    parser = argparse.ArgumentParser(
        prog="convoy agent",
        description="Run one robot's agent: Arduino link, Zenoh, leader or follower control.",
        epilog=(
            "examples:\n"
            "  convoy agent --config /etc/convoy/r1.toml\n"
            "  CONVOY_ZENOH__CONNECT='[\"tcp/192.168.1.10:7447\"]' convoy agent --config r1.toml\n"
            "  convoy config dump --role follower > r1.toml   # a commented starting point\n"
            "exit codes: 0 stopped by a signal, 2 bad configuration, 3 fatal runtime error"
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--config", type=Path, help="the robot's TOML file")
    parser.add_argument("--metrics-out", type=Path,
                        help="write latency samples as JSON here on exit (benchmarks)")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``convoy agent`` and ``python -m robots.agent``."""
    args = build_parser().parse_args(argv)
    try:
        settings = load_settings(AgentSettings, args.config)
    except ConvoyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    logging.basicConfig(level=settings.log_level, stream=sys.stderr,
                        format=f"%(asctime)s %(levelname)s {settings.robot_id}: %(message)s")
    from convoy_runtime.proc import install_stop_signals

    stop = threading.Event()
    install_stop_signals(stop)
    agent = Agent(settings)
    code = agent.run(stop)
    if args.metrics_out is not None:
        args.metrics_out.write_text(json.dumps(agent.metrics()))
    return code


if __name__ == "__main__":
    sys.exit(main())
