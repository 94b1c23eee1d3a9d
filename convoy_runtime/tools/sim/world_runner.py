"""The world simulator's shell: the physics of :mod:`convoy_runtime.tools.sim.world` against
its virtual devices and the bus.

:class:`WorldRunner` owns a :class:`~convoy_runtime.tools.sim.world.World`, serves one virtual
Arduino (and optionally one virtual URG-04LX and one simulated camera) per robot on TCP, runs
the physics in real time on its own thread, publishes ground truth and collision events on the
bus and applies fault-injection orders. :func:`run_world` is the ``convoy world`` process.

Size: Long because WorldRunner is one life cycle: the devices it serves, the real-time loop
that steps them with the physics, and the fault orders that unplug, reset and replug them share
its slots and its lock.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import os
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

from convoy_runtime.engine.bus.base import Bus, Received, Subscription
from convoy_runtime.engine.errors import ConfigError, DeviceError
from convoy_runtime.tools.sim.firmware_board import FirmwareBoard, FirmwareServer, build_firmware
from convoy_runtime.tools.sim.raycast import cast_rays
from convoy_runtime.tools.sim.virtual_arduino import VirtualArduino, VirtualArduinoServer
from convoy_runtime.tools.sim.virtual_camera import CameraRenderer, VirtualCameraServer
from convoy_runtime.tools.sim.virtual_urg import VirtualUrg, VirtualUrgServer
from convoy_runtime.tools.sim.world import Collision, RobotParams, World
from convoy_runtime.tools.sim.world_config import SimRobot, WorldSettings
from convoy_runtime.tools.sim.world_map import WorldMap, load_map, open_floor
from protocols import scip
from protocols.keys import fleet_key, sim_control_key, sim_events_key, sim_truth_key
from protocols.messages import (
    GroundTruth,
    SimAction,
    SimControl,
    SimEvent,
    SimEventKind,
)

__all__ = ["RunnerStats", "WorldRunner", "run_world"]

log = logging.getLogger(__name__)

_HISTORY_S = 0.5
"""How much pose history the lidar keeps, to ray-cast from the pose at the scan's own time."""


@dataclass
class RunnerStats:
    """Counters of a :class:`WorldRunner` (a snapshot)."""

    steps: int = 0
    """Physics steps taken."""
    sim_time_s: float = 0.0
    """Simulated time (s)."""
    overruns: int = 0
    """Ticks that began more than one period late."""
    max_late_s: float = 0.0
    """Worst lateness of a tick behind its schedule (s)."""
    lost_s: float = 0.0
    """Wall time not simulated because a late step was capped at ``max_step_s`` (s)."""
    collisions: int = 0
    """Contact episodes (robot–robot and robot–wall) so far."""
    truth_published: int = 0
    """GroundTruth messages published."""
    controls_applied: int = 0
    """SimControl orders applied."""
    controls_rejected: int = 0
    """SimControl orders refused (unknown robot, device error)."""
    board_faults: int = 0
    """Firmware boards cut off because their bridge fell behind real time or died."""
    board_max_lag_s: float = 0.0
    """The worst lag of a firmware board's AVR clock behind real time (s)."""


class _Slot:
    """One robot's devices and bus publisher."""

    def __init__(self, robot: SimRobot, arduino: VirtualArduino | FirmwareBoard,
                 server: VirtualArduinoServer | FirmwareServer, history_len: int) -> None:
        self.robot = robot
        self.id = robot.id
        self.arduino = arduino
        self.server = server
        self.plugged = False
        self.firmware = isinstance(arduino, FirmwareBoard)
        self.faulted = False
        """A firmware board that fell behind real time: unpowered until replugged."""
        self.urg: VirtualUrg | None = None
        self.urg_server: VirtualUrgServer | None = None
        self.lidar_port = robot.lidar_port
        self.camera_server: VirtualCameraServer | None = None
        self.lock = threading.Lock()
        """Serialises the fault operations on this robot's devices."""
        self.history: collections.deque[tuple[float, float, float, float]] = collections.deque(
            maxlen=history_len
        )
        """(monotonic_s, x_m, y_m, yaw_rad) after each physics step."""


def _pose_at(history: collections.deque[tuple[float, float, float, float]],
             at_s: float) -> tuple[float, float, float]:
    """The pose of the newest sample not later than ``at_s`` (the oldest one if all are)."""
    chosen = history[-1]
    for sample in reversed(history):
        chosen = sample
        if sample[0] <= at_s:
            break
    return (chosen[1], chosen[2], chosen[3])


class WorldRunner:
    """The world simulator's shell: a :class:`World`, its virtual devices, the loop and the bus.

    Per robot it serves a virtual Arduino on TCP (``arduino_port``, 0 = a free port) and, when
    the robot has ``lidar = true``, a virtual URG-04LX whose scans ray-cast the map and the other
    robots from the robot's true pose at the scan's time. Every physics step it reads each
    board's wheel setpoints into the world and writes the world's encoder counts back. It
    publishes :class:`GroundTruth` on ``sim_truth_key`` at ``truth_rate_hz``, a
    :class:`SimEvent` per contact episode on ``sim_events_key``, holds a liveliness token on
    ``fleet_key(fleet, "world/alive")`` while running, and applies :class:`SimControl` orders
    received on ``sim_control_key`` (the same faults are plain methods too).

    Args:
        settings: the world's configuration.
        bus: where to publish and subscribe (a :class:`~convoy_runtime.engine.bus.ZenohBus` in the
            process, a :class:`~convoy_runtime.engine.bus.MemoryBus` in tests). Not closed here.
        world_map: the map; default: loaded from ``settings.map_file``.

    Raises:
        ConfigError: the map file is invalid or a robot overlaps a wall or another robot.
    """

    def __init__(self, settings: WorldSettings, *, bus: Bus,
                 world_map: WorldMap | None = None) -> None:
        self.settings = settings
        self._bus = bus
        if world_map is None:
            path = settings.map_path()
            world_map = load_map(path) if path is not None else open_floor()
        self.world = World(world_map, seed=settings.seed)
        self._boards: list[FirmwareBoard] = []
        self._built: tuple[Path, Path] | None = None
        self._lock = threading.Lock()
        self._slots: dict[str, _Slot] = {}
        history_len = max(4, math.ceil(_HISTORY_S / settings.dt_s) + 2)
        for index, robot in enumerate(settings.robots):
            geometry = settings.geometry_of(robot)
            params = RobotParams.from_settings(geometry, settings.dynamics_of(robot))
            try:
                self.world.add_robot(robot.id, x_m=robot.x_m, y_m=robot.y_m,
                                     yaw_rad=robot.yaw_rad, params=params)
            except ConfigError:
                self._close_boards()  # the bridges of the robots placed before it
                raise
            arduino: VirtualArduino | FirmwareBoard
            if settings.board_of(robot) == "firmware":
                arduino = self._firmware_board(geometry.ticks_per_rev,
                                               settings.dynamics_of(robot).full_duty_speed_radps)
            else:
                arduino = VirtualArduino(
                    ticks_per_rev=geometry.ticks_per_rev,
                    telemetry_hz=settings.arduino.telemetry_hz,
                    watchdog_ms=settings.arduino.watchdog_ms,
                    # Like an Uno's bootloader after the DTR reset: HELLO comes a little after
                    # the connection, never inside the port-open of the client (pyserial's
                    # socket:// open flushes its input, which would swallow an instant HELLO).
                    boot_delay_s=0.3,
                )
            server: VirtualArduinoServer | FirmwareServer
            if isinstance(arduino, FirmwareBoard):
                # the bridge serves the port itself: the host's bytes never wait for Python
                server = FirmwareServer(arduino, host=settings.host, port=robot.arduino_port)
            else:
                server = VirtualArduinoServer(arduino, host=settings.host,
                                              port=robot.arduino_port)
            slot = _Slot(robot, arduino, server, history_len)
            slot.history.append((time.monotonic(), robot.x_m, robot.y_m, robot.yaw_rad))
            if robot.lidar:
                slot.urg = VirtualUrg(
                    range_fn=self._range_fn(robot.id),
                    noise_sigma_m=settings.lidar.noise_sigma_m,
                    dropout_probability=settings.lidar.dropout_probability,
                    seed=settings.seed * 1000 + index,
                )
            self._slots[robot.id] = slot
        self._segments = [w.as_tuple() for w in world_map.walls]
        self._obstacles = [c.as_tuple() for c in world_map.circles]
        self._camera_renderer: CameraRenderer | None = None
        for robot in settings.robots:
            if robot.camera:
                self._slots[robot.id].camera_server = self._camera_server(robot)
        sensor = scip.DEFAULT_PARAMETERS
        self._beam_angles_rad = [sensor.step_angle_rad(s)
                                 for s in range(sensor.first_step, sensor.last_step + 1)]
        self._max_range_m = sensor.max_range_mm / 1000.0
        self._stats = RunnerStats()
        # (monotonic s, lateness s) of the latest late ticks, for late_between().
        self._late_ticks: collections.deque[tuple[float, float]] = collections.deque(maxlen=1024)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._control_thread: threading.Thread | None = None
        self._controls: queue.Queue[SimControl] = queue.Queue(maxsize=256)
        self._declared: list[Subscription] = []
        self._truth_pubs = {rid: bus.publisher(sim_truth_key(settings.fleet, rid))
                            for rid in self._slots}
        self._events_pub = bus.publisher(sim_events_key(settings.fleet))
        self._started = False
        self.error: BaseException | None = None
        """The exception that stopped the physics thread, if one did."""

    def _firmware_board(self, ticks_per_rev: int, full_duty_speed_radps: float) -> FirmwareBoard:
        fw = self.settings.firmware
        try:
            if self._built is None and not (fw.elf and fw.bridge):
                self._built = build_firmware()  # once for every board (make is incremental)
            elf = Path(fw.elf) if fw.elf else self._built[0] if self._built else None
            bridge = Path(fw.bridge) if fw.bridge else self._built[1] if self._built else None
            board = FirmwareBoard(
                ticks_per_rev=ticks_per_rev,
                boot_delay_s=fw.boot_delay_ms / 1000.0,
                elf=elf,
                bridge=bridge,
                full_duty_speed_radps=full_duty_speed_radps,
                nice=fw.nice,
            )
        except BaseException:
            self._close_boards()
            raise
        self._boards.append(board)
        return board

    def _close_boards(self) -> None:
        for board in self._boards:
            board.close()
        self._boards.clear()

    # -- lifecycle ------------------------------------------------------------------------------

    def start(self) -> None:
        """Bind every device, write the ports file, join the bus and start the physics loop.

        Raises:
            DeviceError: a port cannot be bound (everything already started is closed again).
            ConfigError: the ports file cannot be written.
        """
        if self._started:
            return
        self._started = True
        try:
            for slot in self._slots.values():
                slot.server.start()
                slot.plugged = True
                if slot.urg is not None:
                    slot.urg_server = self._start_urg(slot.urg, slot.lidar_port)
                    slot.lidar_port = slot.urg_server.port
                if slot.camera_server is not None:
                    slot.camera_server.start()
            if self.settings.ports_file:
                self._write_ports_file(Path(self.settings.ports_file))
            fleet = self.settings.fleet
            self._declared.append(
                self._bus.subscribe(sim_control_key(fleet), SimControl, self._on_control)
            )
            self._publish_event(SimEvent(kind=SimEventKind.STARTED, sender=self._bus.node_id))
            self._stop.clear()
            self._control_thread = threading.Thread(
                target=self._control_loop, name="world-control", daemon=True
            )
            self._control_thread.start()
            self._thread = threading.Thread(target=self._run, name="world-physics", daemon=True)
            self._thread.start()
            # Presence last: whoever waits for it finds the ports file and running devices.
            self._declared.append(self._bus.declare_token(fleet_key(fleet, "world/alive")))
        except BaseException:
            self.close()
            raise
        log.info("world started: map %r, %d robots, ports %s", self.world.map.name,
                 len(self._slots), self.ports)

    def close(self) -> None:
        """Stop the loop and close every device and bus declaration (idempotent)."""
        self._stop.set()
        for thread in (self._thread, self._control_thread):
            if thread is not None:
                thread.join(timeout=5.0)
                if thread.is_alive():
                    log.error("world thread %s did not stop within 5 s", thread.name)
        self._thread = self._control_thread = None
        for sub in reversed(self._declared):
            sub.close()
        self._declared.clear()
        for slot in self._slots.values():
            with slot.lock:
                slot.server.close()
                slot.plugged = False
                if slot.urg_server is not None:
                    slot.urg_server.close()
                    slot.urg_server = None
                if slot.camera_server is not None:
                    slot.camera_server.close()
        self._close_boards()
        if self._started:
            stats = self.stats
            log.info("world stopped: %.1f s simulated in %d steps, %d overruns, %d collisions",
                     stats.sim_time_s, stats.steps, stats.overruns, stats.collisions)
            for rid, slot in self._slots.items():
                board = slot.arduino.stats
                if board.watchdog_trips or board.nacks_sent:
                    log.info("board of %s: %d motor watchdog trips, %d NACKs, %d boots", rid,
                             board.watchdog_trips, board.nacks_sent, board.boots)
        self._started = False

    def __enter__(self) -> WorldRunner:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def running(self) -> bool:
        """The physics thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    # -- accessors ------------------------------------------------------------------------------

    @property
    def robot_ids(self) -> tuple[str, ...]:
        """The simulated robots' ids."""
        return tuple(self._slots)

    @property
    def ports(self) -> dict[str, dict[str, int | None]]:
        """``{robot: {"arduino": port, "lidar": port or None, "camera": port or None}}``
        (ports bound by ``start``)."""
        return {
            rid: {"arduino": slot.server.port,
                  "lidar": slot.lidar_port if slot.urg is not None else None,
                  "camera": (slot.camera_server.port
                             if slot.camera_server is not None and slot.camera_server.listening
                             else None)}
            for rid, slot in self._slots.items()
        }

    @property
    def stats(self) -> RunnerStats:
        """A snapshot of the runner's counters."""
        with self._lock:
            return replace(self._stats, collisions=self.world.collision_count,
                           sim_time_s=self.world.sim_time_s)

    def late_between(self, t0_s: float, t1_s: float) -> float:
        """Worst lateness (s) of a tick that began in [t0_s, t1_s] (monotonic s); 0 if none.

        A measurement taken through the world (a board's watchdog trip, a stop) is uncertain
        by this much on a loaded machine. Only the latest 1024 late ticks are kept.
        """
        with self._lock:
            return max((late for t, late in self._late_ticks if t0_s <= t <= t1_s), default=0.0)

    def truth(self, robot_id: str) -> GroundTruth:
        """The ground truth of ``robot_id`` now (as it would be published)."""
        with self._lock:
            return self._truth_locked(robot_id)

    def arduino(self, robot_id: str) -> VirtualArduino | FirmwareBoard:
        """The virtual Arduino of ``robot_id`` (for tests and tools)."""
        return self._slot(robot_id).arduino

    def urg(self, robot_id: str) -> VirtualUrg | None:
        """The virtual URG of ``robot_id``, or ``None`` if it has no scanner."""
        return self._slot(robot_id).urg

    def camera_server(self, robot_id: str) -> VirtualCameraServer | None:
        """The simulated camera server of ``robot_id``, or ``None`` if it has no camera."""
        return self._slot(robot_id).camera_server

    def plugged(self, robot_id: str) -> bool:
        """Whether the virtual Arduino of ``robot_id`` is plugged in (its port accepts)."""
        return self._slot(robot_id).plugged

    def lidar_plugged(self, robot_id: str) -> bool:
        """Whether the virtual URG of ``robot_id`` is plugged in."""
        return self._slot(robot_id).urg_server is not None

    def _slot(self, robot_id: str) -> _Slot:
        try:
            return self._slots[robot_id]
        except KeyError:
            raise KeyError(f"no robot {robot_id!r} in the world; known: {self.robot_ids}") from None

    # -- fault injection --------------------------------------------------------------------------

    def unplug(self, robot_id: str) -> None:
        """Pull the USB cable of the robot's Arduino: the client's connection closes, the port
        refuses connections, the unpowered board stops the motors. No-op if already unplugged."""
        slot = self._slot(robot_id)
        with slot.lock:
            if not slot.plugged:
                return
            slot.server.close()
            slot.plugged = False
            if isinstance(slot.arduino, FirmwareBoard):
                slot.arduino.power_off()
        log.info("%s: Arduino unplugged", robot_id)

    def replug(self, robot_id: str) -> None:
        """Plug the cable back: the same port accepts again; the board boots (new HELLO on
        connect, disarmed, counters from zero). No-op if plugged.

        Raises:
            DeviceError: the port has been taken by another program meanwhile.
        """
        slot = self._slot(robot_id)
        with slot.lock:
            if slot.plugged:
                return
            slot.arduino.reset("power_on")
            slot.server.start()
            slot.plugged = True
            slot.faulted = False
        log.info("%s: Arduino replugged on port %d", robot_id, slot.server.port)

    def reset_board(self, robot_id: str, cause: str = "external") -> None:
        """Reset the robot's Arduino while connected: it disarms and sends a new HELLO.

        ``cause`` is reported in HELLO: ``"external"``, ``"watchdog"``, ``"brown_out"`` or
        ``"power_on"``.
        """
        self._slot(robot_id).arduino.reset(cause)
        log.info("%s: Arduino reset (%s)", robot_id, cause)

    def unplug_lidar(self, robot_id: str) -> None:
        """Pull the scanner's cable: its connection closes and the port refuses connections.

        Raises:
            KeyError: the robot has no scanner.
        """
        slot = self._lidar_slot(robot_id)
        with slot.lock:
            if slot.urg_server is None:
                return
            slot.urg_server.close()
            slot.urg_server = None
        log.info("%s: lidar unplugged", robot_id)

    def replug_lidar(self, robot_id: str) -> None:
        """Plug the scanner back on the same port (it powers up with the laser off).

        Raises:
            KeyError: the robot has no scanner.
            DeviceError: the port has been taken meanwhile.
        """
        slot = self._lidar_slot(robot_id)
        with slot.lock:
            if slot.urg_server is not None:
                return
            assert slot.urg is not None
            slot.urg.power_cycle(time.monotonic())
            slot.urg_server = self._start_urg(slot.urg, slot.lidar_port)
        log.info("%s: lidar replugged on port %d", robot_id, slot.lidar_port)

    def apply(self, control: SimControl) -> None:
        """Carry out one :class:`SimControl` order.

        Raises:
            KeyError: unknown robot, or a lidar order for a robot without a scanner.
            DeviceError: a replug cannot bind its port.
        """
        actions: dict[SimAction, Callable[[str], None]] = {
            SimAction.UNPLUG: self.unplug,
            SimAction.REPLUG: self.replug,
            SimAction.RESET_BOARD: self.reset_board,
            SimAction.UNPLUG_LIDAR: self.unplug_lidar,
            SimAction.REPLUG_LIDAR: self.replug_lidar,
        }
        actions[control.action](control.robot_id)

    def _lidar_slot(self, robot_id: str) -> _Slot:
        slot = self._slot(robot_id)
        if slot.urg is None:
            raise KeyError(f"robot {robot_id!r} has no lidar")
        return slot

    def _start_urg(self, urg: VirtualUrg, port: int) -> VirtualUrgServer:
        # A new server object per plug: it binds the port it is given, so a replugged
        # scanner comes back at the address the driver knows.
        server = VirtualUrgServer(urg, host=self.settings.host, port=port)
        server.start()
        return server

    # -- bus side -------------------------------------------------------------------------------

    def _on_control(self, received: Received[SimControl]) -> None:
        # Runs on the transport's thread: closing a server joins a thread, so hand it over.
        try:
            self._controls.put_nowait(received.msg)
        except queue.Full:
            with self._lock:
                self._stats.controls_rejected += 1
            log.warning("sim control queue full: dropped %s", received.msg.action)

    def _control_loop(self) -> None:
        while not self._stop.is_set():
            try:
                control = self._controls.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                self.apply(control)
            except (KeyError, DeviceError, ValueError) as exc:
                with self._lock:
                    self._stats.controls_rejected += 1
                log.warning("sim control %s %s refused: %s", control.action, control.robot_id, exc)
                continue
            with self._lock:
                self._stats.controls_applied += 1

    def _publish_event(self, event: SimEvent) -> None:
        self._events_pub.put(event)  # the publisher stamps seq and session

    def _truth_locked(self, robot_id: str) -> GroundTruth:
        return GroundTruth(
            robot_id=robot_id,
            pose=self.world.pose(robot_id),
            twist=self.world.twist(robot_id),
            sim_time_s=self.world.sim_time_s,
            sender=self._bus.node_id,
        )

    def _write_ports_file(self, path: Path) -> None:
        tmp = path.with_name(path.name + ".tmp")
        try:
            tmp.write_text(json.dumps(self.ports, indent=2) + "\n", encoding="utf-8")
            os.replace(tmp, path)
        except OSError as exc:
            raise ConfigError(f"ports_file {path} cannot be written: {exc.strerror}") from None

    # -- lidar ------------------------------------------------------------------------------------

    def _range_fn(self, robot_id: str) -> Callable[[float], list[float]]:
        """True ranges of the robot's scanner at monotonic time ``at_s`` (the scan's start)."""

        def ranges(at_s: float) -> list[float]:
            with self._lock:
                me = self._slots[robot_id]
                x, y, yaw = _pose_at(me.history, at_s)
                others = [(*_pose_at(s.history, at_s)[:2], self.world.params(rid).body_radius_m)
                          for rid, s in self._slots.items() if rid != robot_id]
            mount = self.settings.lidar.mount_x_m
            return cast_rays(
                x + mount * math.cos(yaw), y + mount * math.sin(yaw), yaw,
                self._beam_angles_rad, self._segments, self._obstacles + others,
                self._max_range_m,
            )

        return ranges

    # -- camera -----------------------------------------------------------------------------------

    def _camera_server(self, robot: SimRobot) -> VirtualCameraServer:
        cam = self.settings.camera
        if self._camera_renderer is None:
            # One renderer serves every camera robot: it holds no per-robot state.
            self._camera_renderer = CameraRenderer.from_settings(cam)
        renderer = self._camera_renderer
        robot_id = robot.id

        def render() -> bytes:
            # The newest poses, read under the lock; the casting and encoding run outside it,
            # on the camera server's thread, so physics never waits for a picture.
            with self._lock:
                x, y, yaw = self._slots[robot_id].history[-1][1:]
                others = [(*s.history[-1][1:3], self.world.params(rid).body_radius_m)
                          for rid, s in self._slots.items() if rid != robot_id]
            return renderer.render_jpeg(
                x + cam.mount_x_m * math.cos(yaw), y + cam.mount_x_m * math.sin(yaw), yaw,
                walls=self._segments, obstacles=self._obstacles, robots=others,
            )

        return VirtualCameraServer(render, host=self.settings.host, port=robot.camera_port,
                                   rate_hz=cam.rate_hz)

    # -- physics thread ---------------------------------------------------------------------------

    def _run(self) -> None:
        try:
            self._loop()
        except BaseException as exc:  # a bug: stop the world rather than run it wrong
            self.error = exc
            log.exception("world physics loop failed")

    def _loop(self) -> None:
        settings = self.settings
        dt_s = settings.dt_s
        cap_s = settings.max_step_s
        truth_period_s = 1.0 / settings.truth_rate_hz
        next_truth_s = 0.0
        clock = time.monotonic
        origin_s = clock()
        last_s = origin_s
        tick = 0
        while not self._stop.is_set():
            if settings.realtime:
                tick += 1
                target_s = origin_s + tick * dt_s
                delay_s = target_s - clock()
                if delay_s > 0.0 and self._stop.wait(delay_s):
                    break
                now_s = clock()
                late_s = now_s - target_s
                elapsed_s = now_s - last_s
                if late_s > dt_s:
                    # Late: skip the missed ticks (the grid stays, so no drift) and step the
                    # whole elapsed time at once, up to the cap.
                    tick = math.floor((now_s - origin_s) / dt_s)
                    with self._lock:
                        self._stats.overruns += 1
                        self._stats.max_late_s = max(self._stats.max_late_s, late_s)
                        self._late_ticks.append((now_s, late_s))
                        self._stats.lost_s += max(0.0, elapsed_s - cap_s)
                step_s = min(elapsed_s, cap_s)
            else:
                now_s = clock()
                step_s = dt_s
            last_s = now_s
            events = self._step(step_s, now_s)
            sim_s = self.world.sim_time_s
            if sim_s + 1e-9 >= next_truth_s:
                next_truth_s += truth_period_s
                if next_truth_s <= sim_s:
                    next_truth_s = sim_s + truth_period_s
                self._publish_truths()
            for event in events:
                log.warning("collision %s: %s at (%.2f, %.2f)", event.kind.value,
                            ", ".join(event.robots), event.x_m, event.y_m)
                self._publish_event(SimEvent(
                    kind=event.kind, robots=event.robots, x_m=event.x_m, y_m=event.y_m,
                    sim_time_s=event.sim_time_s, sender=self._bus.node_id,
                ))

    def _step(self, step_s: float, now_s: float) -> list[Collision]:
        """One physics step: boards → motors, world, encoders → boards, board time, history."""
        world = self.world
        slots = list(self._slots.values())
        for slot in slots:
            if slot.plugged:
                # Commands already in the socket count before the board's clock moves on.
                slot.server.poll_input()
        with self._lock:
            for slot in slots:
                left, right = (slot.arduino.wheel_setpoints_radps
                               if slot.plugged and not slot.faulted else (0.0, 0.0))
                world.set_wheel_setpoints(slot.id, left, right)
            events = world.step(step_s)
            sim_s = world.sim_time_s
            for slot in slots:
                x, y, yaw = world.pose_tuple(slot.id)
                slot.history.append((now_s, x, y, yaw))
            self._stats.steps += 1
        for slot in slots:
            if isinstance(slot.arduino, FirmwareBoard):
                # The bridge makes the encoder edges up to the wheels' angles over the next
                # step; an unpowered board sees none and restarts from where the wheels are.
                slot.arduino.set_wheel_angles(*world.wheel_angles_rad(slot.id), step_s)
                self._check_board(slot)
            else:
                # Even an unplugged board follows the wheels, so that a replug starts counting
                # from where the wheels really are.
                slot.arduino.set_encoder_counts(*world.encoder_counts(slot.id))
            if slot.plugged:
                # A served board hands its bytes to the server; anything returned had no
                # client to go to, like a UART with nothing attached.
                slot.arduino.step(sim_s)
        return events

    def _check_board(self, slot: _Slot) -> None:
        """A firmware board whose AVR clock fell behind real time by more than ``max_lag_ms``
        beyond the world's own lateness (or whose bridge died) is a fault, not slower physics:
        the world cuts its power (the port closes, the motors stop, as if unplugged) and
        reports ``board_fault``. A stall of the whole machine delays the world's own ticks as
        much; that is the world's overrun (counted), not the board's fault. Only a board that
        is armed or driving its motors is judged: a disarmed one with its motors off only
        answers late while it catches up. The lag judged is the worst the board reported while it
        drove its motors since the last check, so a stall whose reports arrive in one burst is
        not missed."""
        board = slot.arduino
        assert isinstance(board, FirmwareBoard)
        driving_peak_s = board.take_driving_lag_peak()
        lag_s = max(board.lag_s, driving_peak_s)
        now_s = time.monotonic()
        with self._lock:
            self._stats.board_max_lag_s = max(self._stats.board_max_lag_s, lag_s)
            world_late_s = max((late for t, late in self._late_ticks if t >= now_s - 1.0),
                               default=0.0)
        if slot.faulted or not slot.plugged:
            return
        if not board.armed and board.motor_duties == (0.0, 0.0) and driving_peak_s == 0.0:
            return  # nothing it drives can go wrong: it catches up (a busy start, say)
        limit_s = self.settings.firmware.max_lag_ms / 1000.0
        if lag_s - world_late_s <= limit_s and board.alive:
            return
        slot.faulted = True
        with self._lock:
            self._stats.board_faults += 1
        why = ("its bridge exited" if not board.alive
               else f"its AVR clock is {lag_s * 1000:.0f} ms behind real time, the world "
                    f"{world_late_s * 1000:.0f} ms (limit {limit_s * 1000:.0f} ms beyond the "
                    "world's): this machine cannot run it in real time")
        log.error("%s: firmware board fault, board powered off: %s", slot.id, why)
        self._publish_event(SimEvent(kind=SimEventKind.BOARD_FAULT, robots=(slot.id,),
                                     sim_time_s=self.world.sim_time_s, sender=self._bus.node_id))
        # Closing the server joins its thread: the control thread does it.
        try:
            self._controls.put_nowait(SimControl(action=SimAction.UNPLUG, robot_id=slot.id,
                                                 sender=self._bus.node_id))
        except queue.Full:
            board.power_off()

    def _publish_truths(self) -> None:
        with self._lock:
            truths = [self._truth_locked(rid) for rid in self._slots]
            self._stats.truth_published += len(truths)
        for truth in truths:
            self._truth_pubs[truth.robot_id].put(truth)


def run_world(settings: WorldSettings, *, stop: threading.Event, bus: Bus | None = None) -> None:
    """The ``convoy world`` process: run the simulated world until ``stop`` is set.

    Opens a Zenoh session from ``settings.zenoh`` unless ``bus`` is given (then that bus is
    used and left open), starts a :class:`WorldRunner`, and on ``stop`` closes every device
    server, the bus declarations and the session. The CLI sets ``stop`` on SIGINT/SIGTERM.

    Raises:
        ConfigError: bad map file or robot placement; ports file not writable.
        DeviceError: a device port cannot be bound.
        BusError: the Zenoh session cannot be opened.
        RuntimeError: the physics loop failed (the cause is chained).
    """
    own_bus = bus is None
    if bus is None:
        from convoy_runtime.engine.bus.zenoh_bus import ZenohBus

        bus = ZenohBus(settings.zenoh, node_id="world", stop=stop)
    cpu_start_s = time.process_time()
    wall_start_s = time.monotonic()
    try:
        runner = WorldRunner(settings, bus=bus)
        runner.start()
        try:
            while not stop.wait(0.2):
                if runner.error is not None:
                    raise RuntimeError("the world's physics loop failed") from runner.error
        finally:
            runner.close()
            wall_s = time.monotonic() - wall_start_s
            if wall_s > 0:
                log.info("world used %.1f %% of a core over %.1f s",
                         100.0 * (time.process_time() - cpu_start_s) / wall_s, wall_s)
    finally:
        if own_bus:
            bus.close()
