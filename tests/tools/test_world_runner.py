"""The world simulator's shell over MemoryBus and real TCP sockets on 127.0.0.1.

Timing is judged in simulated time (``GroundTruth.sim_time_s``) or in the board's own clock
(TELEMETRY ``millis_ms``), not on this thread's wall clock: on a loaded machine this thread,
the world's physics thread or the whole process may be descheduled for 100-500 ms at any
moment. A late physics step is capped at ``max_step_s``, so a stalled world just simulates
less; a stalled test thread can let a SET_WHEELS ttl run out, so :func:`_drive` re-ARMs a board
whose watchdog tripped. Wall-clock waits are deadlines that return as soon as the thing happens.
"""

from __future__ import annotations

import json
import math
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from convoy_runtime.engine.bus import MemoryBus, MemoryNetwork, Received
from convoy_runtime.engine.config import GeometrySettings
from convoy_runtime.tools.sim.world_config import DynamicsSettings, WorldSettings
from convoy_runtime.tools.sim.world_runner import WorldRunner, run_world
from protocols import scip
from protocols.arduino_link import (
    Ack,
    Arm,
    FrameDecoder,
    Hello,
    ResetCause,
    SetWheels,
    Telemetry,
    TelemetryFlags,
    encode_frame,
)
from protocols.keys import fleet_key, sim_control_key, sim_events_key, sim_truth_key
from protocols.messages import GroundTruth, SimAction, SimControl, SimEvent, SimEventKind
from tests.conftest import wait_until

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]

FLEET = "t"


WAIT_S = 10.0
"""Deadline of every wait for the world or a board (HELLO alone takes 0.3 s of boot delay)."""

# The motor model of the test world (the default [dynamics] and [geometry]): a first-order lag
# of TAU_S behind the setpoint, at most ACCEL_RADPS2 of wheel acceleration.
_GEOMETRY = GeometrySettings()
_DYNAMICS = DynamicsSettings()
WHEEL_RADIUS_M = _GEOMETRY.wheel_radius_m
TICKS_PER_RAD = _GEOMETRY.ticks_per_rev / (2 * math.pi)
TAU_S = _DYNAMICS.motor_time_constant_s
ACCEL_RADPS2 = _DYNAMICS.max_wheel_accel_radps2


def _braking_time_s(from_radps: float, to_radps: float) -> float:
    """Time the model's wheel takes to slow from one speed to a lower one at setpoint 0: an
    acceleration-limited ramp down to ACCEL_RADPS2 * TAU_S, then the exponential lag."""
    knee = ACCEL_RADPS2 * TAU_S
    ramp_s = max(0.0, from_radps - knee) / ACCEL_RADPS2
    return ramp_s + TAU_S * math.log(min(from_radps, knee) / to_radps)


def _braking_roll_rad(from_radps: float) -> float:
    """How far the model's wheel turns from ``from_radps`` to standstill at setpoint 0."""
    knee = ACCEL_RADPS2 * TAU_S
    if from_radps <= knee:
        return from_radps * TAU_S
    return (from_radps**2 - knee**2) / (2 * ACCEL_RADPS2) + knee * TAU_S


def _port(world: WorldRunner, robot_id: str, device: str) -> int:
    port = world.ports[robot_id][device]
    assert port is not None
    return port


def _settings(tmp_path: Path, **overrides: object) -> WorldSettings:
    data: dict[str, object] = {
        "fleet": FLEET,
        "map_file": "lab",
        "ports_file": str(tmp_path / "ports.json"),
        "robots": [
            {"id": "r1", "x_m": 4.0, "y_m": 3.0, "lidar": True},
            {"id": "r2", "x_m": 5.0, "y_m": 3.0},
        ],
    }
    data.update(overrides)
    return WorldSettings.model_validate(data)


@pytest.fixture
def network() -> MemoryNetwork:
    return MemoryNetwork()


@pytest.fixture
def runner(tmp_path: Path, network: MemoryNetwork) -> Iterator[WorldRunner]:
    world = WorldRunner(_settings(tmp_path), bus=MemoryBus("world", network))
    world.start()
    try:
        yield world
    finally:
        world.close()


@pytest.fixture
def lone_runner(tmp_path: Path, network: MemoryNetwork) -> Iterator[WorldRunner]:
    """r1 alone at (1, 3) facing +x, 6.9 m short of the wall: however often stalls restart a
    drive, it cannot reach anything within the drive's deadline (20 s at 0.165 m/s: 3.3 m)."""
    settings = _settings(tmp_path, robots=[{"id": "r1", "x_m": 1.0, "y_m": 3.0}])
    world = WorldRunner(settings, bus=MemoryBus("world", network))
    world.start()
    try:
        yield world
    finally:
        world.close()


class Board:
    """A minimal host for a virtual Arduino port: frames in, frames out.

    ``frames`` holds what :meth:`wait_for` has not taken yet; ``log`` every frame received, in
    the order the board sent them.
    """

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=WAIT_S)
        self.sock.settimeout(0.05)
        self.decoder = FrameDecoder()
        self.frames: list[object] = []
        self.log: list[object] = []
        self.seq = 0

    def send(self, frame: object) -> int:
        """Send ``frame``; returns the sequence number it went with."""
        seq = self.seq
        self.sock.sendall(encode_frame(frame, seq))  # type: ignore[arg-type]
        self.seq = (seq + 1) & 0xFF
        return seq

    def pump(self) -> bool:
        """Read what is there; False once the peer closed the connection."""
        try:
            data = self.sock.recv(4096)
        except TimeoutError:
            return True
        except OSError:
            return False
        if not data:
            return False
        received = [r.frame for r in self.decoder.feed(data)]
        self.frames += received
        self.log += received
        return True

    def wait_for(self, kind: type, timeout_s: float = WAIT_S,
                 match: Callable[[object], bool] = lambda frame: True) -> object:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for frame in self.frames:
                if isinstance(frame, kind) and match(frame):
                    self.frames.remove(frame)
                    return frame
            if not self.pump():
                break
        raise AssertionError(f"no {kind.__name__} within {timeout_s} s")

    def wait_for_ack(self, seq: int, timeout_s: float = WAIT_S) -> None:
        """Wait until the board accepted the frame sent with ``seq``."""
        self.wait_for(Ack, timeout_s, lambda f: isinstance(f, Ack) and f.acked_seq == seq)

    def closed_by_peer(self, timeout_s: float = WAIT_S) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if not self.pump():
                return True
        return False

    def close(self) -> None:
        self.sock.close()


DRIVE_TIMEOUT_S = 20.0
"""Deadline of a drive: each stall of this thread past the ttl restarts its armed run."""


def _drive(
    world: WorldRunner, robot_id: str, board: Board, left_mradps: int, right_mradps: int,
    done: Callable[[float, float], bool], timeout_s: float = DRIVE_TIMEOUT_S,
) -> tuple[float, float]:
    """ARM the board, then send SET_WHEELS (ttl 300 ms) every ~50 ms until
    ``done(since_s, now_s)``.

    ``since_s`` is the simulated time read just after sending the first SET_WHEELS that
    followed the latest ARM (the board takes bytes already in its socket before its clock moves
    on), ``now_s`` the current simulated time; no watchdog trip happened in between. A stall of
    this thread longer than the ttl trips the board's latched watchdog: then the board is ARMed
    again and ``since_s`` restarts.

    Returns:
        (since_s, now_s) of the call of ``done`` that ended the drive.
    """
    arduino = world.arduino(robot_id)
    trips = arduino.stats.watchdog_trips
    board.send(Arm())
    since_s: float | None = None
    deadline = time.monotonic() + timeout_s
    while True:
        now_s = world.stats.sim_time_s  # read before the trip count: no trip before now_s
        tripped = arduino.stats.watchdog_trips
        if tripped != trips:
            trips = tripped
            board.send(Arm())
            since_s = None
        elif since_s is not None and done(since_s, now_s):
            return since_s, now_s
        assert time.monotonic() < deadline, f"drive not done within {timeout_s} s"
        board.send(SetWheels(left_mradps, right_mradps, 300))
        if since_s is None:
            since_s = world.stats.sim_time_s
        board.pump()
        time.sleep(0.05)


def test_ports_file_and_presence(runner: WorldRunner, tmp_path: Path,
                                 network: MemoryNetwork) -> None:
    ports = json.loads((tmp_path / "ports.json").read_text())
    assert ports == runner.ports
    assert ports["r1"]["arduino"] > 0 and ports["r1"]["lidar"] > 0
    assert ports["r2"]["lidar"] is None
    observer = MemoryBus("observer", network)
    assert observer.present(fleet_key(FLEET, "world/alive")) == [fleet_key(FLEET, "world/alive")]


def test_arduino_drives_the_robot_and_watchdog_stops_it(
    lone_runner: WorldRunner, network: MemoryNetwork
) -> None:
    runner = lone_runner
    observer = MemoryBus("observer", network)
    truths: list[GroundTruth] = []
    observer.subscribe(sim_truth_key(FLEET, "r1"), GroundTruth,
                       lambda rx: truths.append(rx.msg))
    cruise_radps = 5.0
    cruise_mps = cruise_radps * WHEEL_RADIUS_M  # 0.165 m/s
    board = Board(_port(runner, "r1", "arduino"))
    try:
        hello = board.wait_for(Hello)
        assert isinstance(hello, Hello) and hello.reset_flags & ResetCause.EXTERNAL
        # One second of simulated time driving without a watchdog trip, however long it takes.
        since_s, until_s = _drive(runner, "r1", board, 5000, 5000,
                                  lambda since_s, now_s: now_s - since_s >= 1.0)
        # From 0.3 s after the (re)ARM the wheels have settled (the lag is 50 ms): the robot
        # runs straight at wheel speed x radius, and its pose moves at that speed in sim time.
        cruising = [t for t in list(truths) if since_s + 0.3 <= t.sim_time_s <= until_s]
        assert len(cruising) >= 10
        for truth in cruising:
            assert truth.twist.v_mps == pytest.approx(cruise_mps, abs=0.002), truth
            assert truth.pose.y_m == pytest.approx(3.0, abs=1e-6), truth
        first, last = cruising[0], cruising[-1]
        assert last.pose.x_m - first.pose.x_m == pytest.approx(
            cruise_mps * (last.sim_time_s - first.sim_time_s), abs=2e-3)
        assert last.pose.x_m > 1.1

        # Commands stop: the board's watchdog (300 ms) stops the motors.
        stopped_at = time.monotonic()
        assert wait_until(lambda: board.pump() and abs(runner.truth("r1").twist.v_mps) < 1e-3,
                          timeout_s=WAIT_S)
        # Loose: the watchdog and the braking are judged in the board's and the sim's time below.
        assert time.monotonic() - stopped_at < 3.0
        assert not runner.arduino("r1").armed
        resting = runner.truth("r1").pose.x_m
        time.sleep(0.2)
        assert runner.truth("r1").pose.x_m == pytest.approx(resting, abs=1e-3)

        # In the board's clock (TELEMETRY millis): the last command it took (the last ACK) came
        # between two telemetry frames, and the watchdog tripped at the first step 300 ms
        # after it, i.e. after the last frame still ARMED and not after the first TRIPPED one.
        def trip_and_rest() -> tuple[int, list[Telemetry]] | None:
            board.pump()
            ack_at = max(i for i, f in enumerate(board.log) if isinstance(f, Ack))
            after = [f for f in board.log[ack_at:] if isinstance(f, Telemetry)]
            trip = next((k for k, f in enumerate(after)
                         if f.flags & TelemetryFlags.WATCHDOG_TRIPPED), None)
            if trip is None or after[-1].millis_ms < after[trip].millis_ms + 400:
                return None  # not yet standing still for sure (braking takes ~0.3 s)
            return ack_at, after

        assert wait_until(lambda: trip_and_rest() is not None, timeout_s=WAIT_S)
        found = trip_and_rest()
        assert found is not None
        ack_at, after = found
        before = [f for f in board.log[:ack_at] if isinstance(f, Telemetry)]
        trip = next(k for k, f in enumerate(after) if f.flags & TelemetryFlags.WATCHDOG_TRIPPED)
        assert before and trip > 0
        armed, tripped, rest = after[trip - 1], after[trip], after[-1]
        assert armed.flags & TelemetryFlags.ARMED and not tripped.flags & TelemetryFlags.ARMED
        assert armed.left_count > 500
        # (± 1 ms: millis are floored.)
        assert tripped.millis_ms >= before[-1].millis_ms + 300 - 1, (before[-1], armed, tripped)
        assert armed.millis_ms <= after[0].millis_ms + 300 + 1, (after[0], armed, tripped)
        # The motors stopped at the trip: from the last ARMED frame on, the wheels turned at
        # cruise up to the trip (not before 300 ms after the command, not after the first
        # TRIPPED frame), then what the lag model brakes from cruise (83 ticks). Slack: the
        # model's discretisation at late (up to 50 ms) steps, and the floored millis and counts.
        braking_ticks = _braking_roll_rad(cruise_radps) * TICKS_PER_RAD
        earliest_trip_ms = max(armed.millis_ms, before[-1].millis_ms + 300) - 1
        latest_trip_ms = tripped.millis_ms + 1

        def ticks_at_cruise(until_ms: int) -> float:
            return cruise_radps * (until_ms - armed.millis_ms) / 1000.0 * TICKS_PER_RAD

        least = braking_ticks + ticks_at_cruise(earliest_trip_ms) - 6
        most = braking_ticks + ticks_at_cruise(latest_trip_ms) + 6
        for turned in (rest.left_count - armed.left_count, rest.right_count - armed.right_count):
            assert least <= turned <= most, (turned, least, most, before[-1], armed, tripped)
    finally:
        board.close()

    # The braking in simulated time: a truth's speed is the mean over the step before it, and
    # that step began after the truth before, so the speed fell through a level between the
    # last truth but one above it and the first truth below it. From 0.15 m/s to 1 mm/s the
    # model takes 64 ms of ramp (40 rad/s²) and 210 ms of lag (tau 50 ms); 10 ms of slack for
    # its discretisation.
    samples = [t for t in list(truths) if t.sim_time_s >= since_s + 0.3]
    slow_mps, still_mps = 0.15, 1e-3
    i = next(k for k, t in enumerate(samples) if t.twist.v_mps < slow_mps)
    j = next(k for k in range(i, len(samples)) if samples[k].twist.v_mps < still_mps)
    assert i >= 2
    shortest_s = samples[j - 2].sim_time_s - samples[i].sim_time_s
    longest_s = samples[j].sim_time_s - samples[i - 2].sim_time_s
    model_s = _braking_time_s(slow_mps / WHEEL_RADIUS_M, still_mps / WHEEL_RADIUS_M)
    assert shortest_s - 0.01 <= model_s <= longest_s + 0.01, (
        shortest_s, model_s, longest_s, samples[i - 2:j + 1])
    # Ground truth was published at ~50 Hz with increasing sequence numbers.
    assert len(truths) > 40
    assert [t.seq for t in truths[:5]] == sorted(t.seq for t in truths[:5])
    assert truths[-1].robot_id == "r1" and truths[-1].sender == "world"


def test_unplug_and_replug_over_the_bus(runner: WorldRunner, network: MemoryNetwork) -> None:
    operator = MemoryBus("operator", network)
    port = _port(runner, "r2", "arduino")
    board = Board(port)
    try:
        board.wait_for(Hello)
        operator.publish(sim_control_key(FLEET), SimControl(action=SimAction.UNPLUG,
                                                            robot_id="r2"))
        assert board.closed_by_peer()
        assert wait_until(lambda: not runner.plugged("r2"), timeout_s=WAIT_S)
        with pytest.raises(OSError):
            socket.create_connection(("127.0.0.1", port), timeout=1.0).close()
    finally:
        board.close()
    operator.publish(sim_control_key(FLEET), SimControl(action=SimAction.REPLUG, robot_id="r2"))
    assert wait_until(lambda: runner.plugged("r2"), timeout_s=WAIT_S)
    board = Board(port)
    try:
        assert isinstance(board.wait_for(Hello), Hello)
    finally:
        board.close()
    # An order for a robot that does not exist is counted, not fatal.
    operator.publish(sim_control_key(FLEET), SimControl(action=SimAction.UNPLUG,
                                                        robot_id="ghost"))
    assert wait_until(lambda: runner.stats.controls_rejected == 1, timeout_s=WAIT_S)
    assert runner.stats.controls_applied == 2


def test_reset_board_sends_a_new_hello(runner: WorldRunner) -> None:
    arduino = runner.arduino("r1")
    board = Board(_port(runner, "r1", "arduino"))
    try:
        board.wait_for(Hello)
        # The board must still be armed when it is reset, or "the reset disarms it" proves
        # nothing. Nothing keeps it armed beyond the 300 ms watchdog, which a stall of this
        # thread can outlast: if the watchdog tripped before the reset, try again.
        for _attempt in range(5):
            trips = arduino.stats.watchdog_trips
            arm_seq = board.send(Arm())
            board.wait_for_ack(arm_seq)
            runner.reset_board("r1", "watchdog")
            assert not arduino.armed
            hello = board.wait_for(Hello)
            assert isinstance(hello, Hello) and hello.reset_flags & ResetCause.WATCHDOG
            assert not arduino.armed
            if arduino.stats.watchdog_trips == trips:
                break  # armed from the ACK until the reset: the reset disarmed it
        else:
            pytest.fail("the motor watchdog tripped before every reset")
    finally:
        board.close()


def test_collision_is_published_once(tmp_path: Path, network: MemoryNetwork) -> None:
    settings = _settings(tmp_path, robots=[{"id": "r1", "x_m": 7.75, "y_m": 3.0}])
    events: list[SimEvent] = []
    observer = MemoryBus("observer", network)
    observer.subscribe(sim_events_key(FLEET), SimEvent,
                       lambda rx: events.append(rx.msg))
    with WorldRunner(settings, bus=MemoryBus("world", network)) as world:
        board = Board(_port(world, "r1", "arduino"))
        try:
            board.wait_for(Hello)
            # Into the wall 0.15 m ahead (contact comes ~0.8 s of sim time in), then on
            # pushing against it for 0.7 s of sim time: still one contact episode.
            _drive(world, "r1", board, 6000, 6000,
                   lambda since_s, now_s: world.stats.collisions >= 1)
            hit_s = world.stats.sim_time_s
            _drive(world, "r1", board, 6000, 6000,
                   lambda since_s, now_s: now_s - hit_s >= 0.7)
        finally:
            board.close()
        assert world.stats.collisions == 1
        # Stopped up to the wall (x = 8 m, body radius 0.1 m).
        assert world.truth("r1").pose.x_m == pytest.approx(7.9, abs=1e-3)
    kinds = [e.kind for e in events]
    assert kinds.count(SimEventKind.COLLISION_WALL) == 1
    wall = next(e for e in events if e.kind is SimEventKind.COLLISION_WALL)
    assert wall.robots == ("r1",) and wall.x_m == pytest.approx(8.0)


def _scan(port: int) -> scip.ScanReply:
    sock = socket.create_connection(("127.0.0.1", port), timeout=WAIT_S)
    try:
        sock.sendall(scip.build_md(start_step=44, end_step=725, num_scans=1))
        buffer = b""
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            buffer += sock.recv(65536)
            while (end := scip.find_reply_end(buffer)) >= 0:
                reply = scip.parse_reply(buffer[:end])
                buffer = buffer[end:]
                if reply.status == "99":
                    return scip.decode_scan(reply)
        raise AssertionError(f"no scan within {WAIT_S} s")
    finally:
        sock.close()


def test_lidar_sees_the_lab_walls_and_the_other_robot(runner: WorldRunner) -> None:
    scan = _scan(_port(runner, "r1", "lidar"))
    params = scip.DEFAULT_PARAMETERS

    def range_at(angle_rad: float) -> float:
        step = params.front_step + round(angle_rad / params.angle_increment_rad)
        return scan.ranges_mm[step - params.first_step] / 1000.0

    mount = runner.settings.lidar.mount_x_m
    # r1 is at (4, 3) facing +x in the 8 m x 6 m hall; r2 (radius 0.1) stands at (5, 3).
    assert range_at(0.0) == pytest.approx(5.0 - 0.1 - (4.0 + mount), abs=0.05)
    assert range_at(math.pi / 2) == pytest.approx(3.0, abs=0.05)
    assert range_at(-math.pi / 2) == pytest.approx(3.0, abs=0.05)
    # Towards the lower-right corner's wall at 60° below ahead: y = 0 at 3 / sin(60°).
    assert range_at(-math.pi / 3) == pytest.approx(3.0 / math.sin(math.pi / 3), abs=0.05)


def test_unplug_lidar_closes_its_port(runner: WorldRunner) -> None:
    port = _port(runner, "r1", "lidar")
    runner.unplug_lidar("r1")
    assert not runner.lidar_plugged("r1")
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", port), timeout=1.0).close()
    runner.replug_lidar("r1")
    assert runner.ports["r1"]["lidar"] == port
    assert len(_scan(port).ranges_mm) == 682
    with pytest.raises(KeyError, match="no lidar"):
        runner.unplug_lidar("r2")


def test_run_world_stops_cleanly(tmp_path: Path, network: MemoryNetwork) -> None:
    settings = _settings(tmp_path)
    stop = threading.Event()
    bus = MemoryBus("world", network)
    observer = MemoryBus("observer", network)
    started: list[Received[SimEvent]] = []
    observer.subscribe(sim_events_key(FLEET), SimEvent, started.append)
    before = {t.name for t in threading.enumerate()}
    thread = threading.Thread(target=run_world, args=(settings,),
                              kwargs={"stop": stop, "bus": bus})
    thread.start()
    assert wait_until(lambda: bool(observer.present(fleet_key(FLEET, "world/alive"))),
                      timeout_s=5.0)
    assert started and started[0].msg.kind is SimEventKind.STARTED
    ports = json.loads((tmp_path / "ports.json").read_text())
    stop.set()
    thread.join(timeout=10.0)
    assert not thread.is_alive()
    assert observer.present(fleet_key(FLEET, "world/alive")) == []
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", ports["r1"]["arduino"]), timeout=1.0).close()
    leftover = {t.name for t in threading.enumerate()} - before
    assert not {n for n in leftover if n.startswith(("world-", "virtual-"))}
