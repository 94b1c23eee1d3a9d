"""The Arduino host driver against the virtual Arduino over TCP, and against ``loop://``."""

from __future__ import annotations

import itertools
import math
import socket
import threading
import time
from collections.abc import Callable, Iterator

import pytest
import serial

from convoy_runtime.engine.errors import DeviceError
from convoy_runtime.tools.sim.virtual_arduino import VirtualArduino, VirtualArduinoServer
from protocols.arduino_link import FrameDecoder, FrameType, Hello, Telemetry
from robots.arduino import ArduinoLink, LinkState
from robots.serial_port import raw_descriptor

pytestmark = pytest.mark.timeout(60)

WHEEL_RADIUS_M = 0.03
WHEEL_BASE_M = 0.15
TICKS_PER_REV = 360


def wait_for(condition: Callable[[], bool], timeout_s: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.005)
    return condition()


class World:
    """A minimal world: steps the board at 200 Hz and turns its setpoints into encoder counts.

    It also records, in the board's clock, each step at which the setpoints changed, with the
    time since the step before: a test can judge the board's timing from these, however late a
    loaded machine ran this thread or the test's own.
    """

    def __init__(self, arduino: VirtualArduino) -> None:
        self.arduino = arduino
        self.stop = threading.Event()
        self.counts_f = [0.0, 0.0]
        self.changes: list[tuple[float, tuple[float, float], float]] = []
        self.thread = threading.Thread(target=self.run, daemon=True)

    def run(self) -> None:
        last_s = time.monotonic()
        setpoints = self.arduino.wheel_setpoints_radps
        while not self.stop.wait(0.005):
            now_s = time.monotonic()
            left, right = self.arduino.wheel_setpoints_radps
            for i, speed in enumerate((left, right)):
                self.counts_f[i] += speed * (now_s - last_s) * TICKS_PER_REV / (2 * math.pi)
            self.arduino.set_encoder_counts(int(self.counts_f[0]), int(self.counts_f[1]))
            self.arduino.step(now_s)
            if self.arduino.wheel_setpoints_radps != setpoints:
                setpoints = self.arduino.wheel_setpoints_radps
                self.changes.append((now_s, setpoints, now_s - last_s))
            last_s = now_s

    def first_change_to(
        self, setpoints: tuple[float, float], after_s: float = -math.inf
    ) -> tuple[float, float] | None:
        """(step time, gap to the step before) of the first change to ``setpoints``."""
        for step_s, seen, gap_s in list(self.changes):
            if seen == setpoints and step_s > after_s:
                return step_s, gap_s
        return None


@pytest.fixture
def world_board() -> Iterator[tuple[VirtualArduino, VirtualArduinoServer, World]]:
    arduino = VirtualArduino(ticks_per_rev=TICKS_PER_REV, boot_delay_s=0.05)
    world = World(arduino)
    world.thread.start()
    server = VirtualArduinoServer(arduino)
    server.start()
    try:
        yield arduino, server, world
    finally:
        server.close()
        world.stop.set()
        world.thread.join(timeout=2.0)


@pytest.fixture
def board(
    world_board: tuple[VirtualArduino, VirtualArduinoServer, World],
) -> tuple[VirtualArduino, VirtualArduinoServer]:
    arduino, server, _ = world_board
    return arduino, server


def make_link(url: str, **kwargs: object) -> ArduinoLink:
    return ArduinoLink(
        url,
        wheel_radius_m=WHEEL_RADIUS_M,
        wheel_base_m=WHEEL_BASE_M,
        ticks_per_rev=TICKS_PER_REV,
        hello_timeout_s=2.0,
        reconnect_backoff_s=0.05,
        reconnect_backoff_max_s=0.2,
        ack_timeout_s=3.0,  # an ACK is ~1 ms here; the slack is for a loaded machine's stalls
        **kwargs,  # type: ignore[arg-type]
    )


def test_open_waits_for_hello_then_arms(board: tuple[VirtualArduino, VirtualArduinoServer]) -> None:
    arduino, server = board
    with make_link(server.url) as link:
        status = link.status
        assert status.state is LinkState.CONNECTED and status.connected
        assert status.hello is not None and status.hello.reset_causes == ("external",)
        assert arduino.armed and arduino.ticks_per_rev == TICKS_PER_REV
        assert wait_for(lambda: link.status.armed)
        assert link.ping() < 2.0


def test_commands_reach_setpoints_and_odometry_follows(
    world_board: tuple[VirtualArduino, VirtualArduinoServer, World],
) -> None:
    _, server, world = world_board
    sent: list[tuple[FrameType, int, int]] = []
    with make_link(server.url, on_frame_sent=lambda t, s, ns: sent.append((t, s, ns))) as link:
        v_mps, omega_radps = 0.1, 0.5
        expected_left = (v_mps - omega_radps * WHEEL_BASE_M / 2) / WHEEL_RADIUS_M
        expected_right = (v_mps + omega_radps * WHEEL_BASE_M / 2) / WHEEL_RADIUS_M
        twists: list[tuple[float, float]] = []
        start_s = time.monotonic()
        while time.monotonic() - start_s < 1.0:
            if link.status.watchdog_tripped:
                link.arm()  # this thread was descheduled past the ttl: not what is tested here
            link.set_velocity(v_mps, omega_radps, ttl_ms=200)
            if time.monotonic() - start_s > 0.5:
                twists.append((link.odometry.v_mps, link.odometry.omega_radps))
            time.sleep(0.02)
        assert any(
            seen == pytest.approx((expected_left, expected_right), abs=1e-3)
            for _, seen, _ in world.changes
        ), world.changes
        # The twist while driving (after the velocity window filled), the median so that a
        # stalled sample does not decide.
        v_seen = sorted(v for v, _ in twists)[len(twists) // 2]
        omega_seen = sorted(w for _, w in twists)[len(twists) // 2]
        assert v_seen == pytest.approx(v_mps, rel=0.3)
        assert omega_seen == pytest.approx(omega_radps, rel=0.3)
        link.set_wheels(0.0, 0.0)
        assert wait_for(lambda: link.odometry.v_mps == 0.0)
        # The pose is the arc the world's encoder counts describe, however long the drive took.
        left_m, right_m = (int(c) * 2 * math.pi * WHEEL_RADIUS_M / TICKS_PER_REV
                           for c in world.counts_f)
        dist_m = (left_m + right_m) / 2
        yaw_rad = (right_m - left_m) / WHEEL_BASE_M
        odo = link.odometry
        assert odo.yaw_rad == pytest.approx(yaw_rad, abs=0.02), odo
        assert odo.x_m == pytest.approx(dist_m * math.sin(yaw_rad) / yaw_rad, abs=0.003), odo
        assert odo.y_m == pytest.approx(dist_m * (1 - math.cos(yaw_rad)) / yaw_rad, abs=0.003)
        # ~1 s at 0.1 m/s, 0.5 rad/s.
        assert 0.07 < dist_m < 0.2 and 0.35 < yaw_rad < 1.0, (dist_m, yaw_rad)
    types = [t for t, _, _ in sent]
    assert types[:2] == [FrameType.SET_PARAMS, FrameType.ARM]
    assert FrameType.SET_WHEELS in types
    seqs = [s for _, s, _ in sent]
    assert all((b - a) % 256 == 1 for a, b in itertools.pairwise(seqs))
    stamps_ns = [ns for _, _, ns in sent]
    assert stamps_ns == sorted(stamps_ns)


def test_watchdog_stops_motors_within_300_ms(
    world_board: tuple[VirtualArduino, VirtualArduinoServer, World],
) -> None:
    arduino, server, world = world_board
    with make_link(server.url) as link:
        link.set_wheels(3.0, 3.0, ttl_ms=1000)  # clamped to 300
        # Judged in the board's clock: the command was taken after the step before the one
        # that first showed it, and the stop shows at the first step after the deadline. So
        # the stop comes 300 ms after the command, give or take those two steps' gaps, even
        # if this machine stalled the world's thread or this one. The test waits for the
        # world's records, not for the setpoints: a stalled test thread may see neither the
        # run nor the stop, and the world may not yet have recorded a stop the test just saw.
        assert wait_for(lambda: world.first_change_to((3.0, 3.0)) is not None)
        started = world.first_change_to((3.0, 3.0))
        assert started is not None
        assert wait_for(
            lambda: world.first_change_to((0.0, 0.0), after_s=started[0]) is not None, 5.0)
        stopped = world.first_change_to((0.0, 0.0), after_s=started[0])
        assert stopped is not None
        on_s = stopped[0] - started[0]
        assert 0.3 - started[1] <= on_s <= 0.3 + stopped[1], (on_s, started, stopped)
        assert wait_for(lambda: link.status.watchdog_tripped)
        # Latched: further commands are refused until ARM.
        link.set_wheels(1.0, 1.0)
        assert wait_for(lambda: link.stats.nacks.get("NOT_ARMED", 0) >= 1)
        assert arduino.wheel_setpoints_radps == (0.0, 0.0)
        link.arm()
        link.set_wheels(1.0, 1.0)
        assert wait_for(lambda: arduino.wheel_setpoints_radps == (1.0, 1.0))


def test_estop_latches_until_arm(board: tuple[VirtualArduino, VirtualArduinoServer]) -> None:
    arduino, server = board
    with make_link(server.url) as link:
        link.set_wheels(2.0, 2.0)
        assert wait_for(lambda: arduino.wheel_setpoints_radps == (2.0, 2.0))
        link.estop()
        assert wait_for(lambda: arduino.estop_latched)
        assert arduino.wheel_setpoints_radps == (0.0, 0.0)
        link.set_wheels(2.0, 2.0)
        assert wait_for(lambda: link.stats.nacks.get("ESTOP_LATCHED", 0) == 1)
        link.arm()
        assert not arduino.estop_latched


def test_garbage_on_the_line_is_survived(
    board: tuple[VirtualArduino, VirtualArduinoServer],
) -> None:
    arduino, server = board
    with make_link(server.url) as link:
        for _ in range(20):
            arduino.inject_line_noise(bytes(range(1, 200)) + b"\x00\x13\x37\x00")
            time.sleep(0.01)
        frames_before = link.stats.frames_ok
        assert wait_for(lambda: link.stats.frames_ok > frames_before + 10)
        stats = link.stats
        assert stats.resyncs >= 20 and sum(stats.rejected.values()) == stats.resyncs
        assert link.status.connected and link.status.last_telemetry_age_s is not None
        # Telemetry comes every 20 ms; the bound leaves room for a loaded machine's stalls.
        assert link.status.last_telemetry_age_s < 0.5


def test_board_reset_is_detected_and_rearmed_without_pose_jump(
    board: tuple[VirtualArduino, VirtualArduinoServer],
) -> None:
    arduino, server = board
    with make_link(server.url) as link:
        for _ in range(25):
            link.set_wheels(5.0, 5.0)
            time.sleep(0.02)
        # Stand still first, so the pose before the reset is a fixed figure however late the
        # reset comes on a loaded machine.
        link.set_wheels(0.0, 0.0)
        assert wait_for(lambda: arduino.wheel_setpoints_radps == (0.0, 0.0))
        assert wait_for(lambda: link.odometry.v_mps == 0.0)
        x_before_m = link.odometry.x_m
        assert x_before_m > 0.05
        arduino.reset("watchdog")
        assert wait_for(lambda: link.stats.board_resets == 1)
        assert link.board_resets == 1  # the control loop's cheap read of the same count
        assert wait_for(lambda: arduino.armed)
        hello = link.status.hello
        assert hello is not None and hello.reset_causes == ("watchdog",)
        # The board's counters restarted at 0; the pose must continue, not jump back.
        time.sleep(0.1)
        assert link.odometry.x_m == pytest.approx(x_before_m, abs=0.01)
        link.set_wheels(5.0, 5.0)
        assert wait_for(lambda: arduino.wheel_setpoints_radps == (5.0, 5.0))


def test_client_dropped_driver_reconnects(
    board: tuple[VirtualArduino, VirtualArduinoServer],
) -> None:
    arduino, server = board
    with make_link(server.url) as link:
        assert server.drop_client()
        assert wait_for(lambda: link.stats.reconnects == 1, 3.0)
        assert wait_for(lambda: link.status.connected and link.status.armed, 3.0)
        assert link.stats.board_resets == 0
        link.set_wheels(1.0, -1.0)
        assert wait_for(lambda: arduino.wheel_setpoints_radps == (1.0, -1.0))


def test_device_gone_for_a_while_then_back(
    board: tuple[VirtualArduino, VirtualArduinoServer],
) -> None:
    _, server = board
    with make_link(server.url) as link:
        server.close()
        assert wait_for(lambda: link.status.state is LinkState.RECONNECTING)
        with pytest.raises(DeviceError):
            link.set_wheels(1.0, 1.0)
        time.sleep(0.5)
        server.start()
        assert wait_for(lambda: link.status.connected and link.status.armed, 5.0)
        assert link.stats.reconnects >= 1


def test_missing_device_raises_device_error_naming_it() -> None:
    with pytest.raises(DeviceError, match="/dev/ttyNOSUCHARDUINO"):
        make_link("/dev/ttyNOSUCHARDUINO").open()
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    with pytest.raises(DeviceError, match=f"socket://127.0.0.1:{port}"):
        make_link(f"socket://127.0.0.1:{port}").open()


def test_silent_port_raises_no_hello() -> None:
    # loop:// echoes what the host writes and never says HELLO.
    link = ArduinoLink(
        "loop://",
        wheel_radius_m=WHEEL_RADIUS_M,
        wheel_base_m=WHEEL_BASE_M,
        ticks_per_rev=TICKS_PER_REV,
        hello_timeout_s=0.3,
        ack_timeout_s=0.1,
    )
    with pytest.raises(DeviceError, match=r"no HELLO.*loop://"):
        link.open()
    assert link.status.state is LinkState.CLOSED


def test_virtual_arduino_without_server_boot_and_counts() -> None:
    arduino = VirtualArduino(ticks_per_rev=100)
    decoder = FrameDecoder()
    frames = decoder.feed(arduino.step(10.0))
    assert isinstance(frames[0].frame, Hello) and frames[0].frame.reset_causes == ("power_on",)
    arduino.set_encoder_counts(1000, 2000)
    arduino.reset("external")
    arduino.set_encoder_counts(1010, 2020)
    out = arduino.step(10.1) + arduino.step(10.2)
    tel = [r.frame for r in decoder.feed(out) if isinstance(r.frame, Telemetry)]
    assert tel and (tel[-1].left_count, tel[-1].right_count) == (10, 20)
    assert tel[-1].millis_ms == 100


class PushedWorld(World):
    """The wheels turn at a fixed speed whatever the board commands (a robot coasting, or
    pushed): what the encoders count is the true travel, resets or not."""

    def __init__(self, arduino: VirtualArduino, wheel_radps: float) -> None:
        super().__init__(arduino)
        self.wheel_radps = wheel_radps

    def run(self) -> None:
        last_s = time.monotonic()
        while not self.stop.wait(0.005):
            now_s = time.monotonic()
            for i in (0, 1):
                self.counts_f[i] += self.wheel_radps * (now_s - last_s) * TICKS_PER_REV / (
                    2 * math.pi)
            self.arduino.set_encoder_counts(int(self.counts_f[0]), int(self.counts_f[1]))
            self.arduino.step(now_s)
            last_s = now_s

    def travelled_m(self) -> float:
        return self.counts_f[0] * 2 * math.pi * WHEEL_RADIUS_M / TICKS_PER_REV


def test_a_board_reset_while_driving_loses_no_travel() -> None:
    """The wheels keep turning through a reset with a 0.3 s boot: the first frame of the new
    boot counts from zero, where the board's counters started. (Dropping that frame's counts
    left the odometry 0.3 s of driving, 6 cm, behind for good.)"""
    arduino = VirtualArduino(ticks_per_rev=TICKS_PER_REV, boot_delay_s=0.3)
    world = PushedWorld(arduino, wheel_radps=0.2 / WHEEL_RADIUS_M)  # 0.2 m/s
    world.thread.start()
    server = VirtualArduinoServer(arduino)
    server.start()
    try:
        with make_link(server.url) as link:
            assert wait_for(lambda: link.odometry.x_m > 0.05)
            x0_m, true0_m = link.odometry.x_m, world.travelled_m()
            arduino.reset("watchdog")
            assert wait_for(lambda: link.stats.board_resets == 1 and link.status.armed)
            assert wait_for(lambda: link.odometry.x_m > x0_m + 0.3, timeout_s=5.0)
            moved_m = link.odometry.x_m - x0_m
            true_m = world.travelled_m() - true0_m
            # Frames come every 20 ms, the world turns the wheels every 5 ms: each pose read
            # trails the counts by up to two frames of driving (0.2 m/s x 40 ms), not by the
            # 0.3 s boot.
            assert abs(moved_m - true_m) <= 0.02, (moved_m, true_m)
    finally:
        server.close()
        world.stop.set()
        world.thread.join(timeout=2.0)


def test_the_boards_host_side_state_follows_its_frames() -> None:
    """The state properties every simulated board shares read what the board told the host:
    armed after ARM, ESTOP latched after ESTOP; ``stats`` is a copy (its ``rejected`` too)."""
    from protocols.arduino_link import Arm, Estop, encode_frame

    board = VirtualArduino(ticks_per_rev=TICKS_PER_REV)
    assert board.now_s is None and not board.booted
    board.step(0.0)
    assert board.booted and board.now_s == 0.0 and not board.armed
    board.receive(encode_frame(Arm(), 0), 0.01)
    assert board.armed and not board.estop_latched and not board.watchdog_tripped
    board.step(1.0)  # no SET_WHEELS within the watchdog period
    assert board.watchdog_tripped and not board.armed
    board.receive(encode_frame(Estop(), 1), 1.01)
    assert board.estop_latched
    board.receive(b"\x05\x01\x02\x00", 1.02)  # a frame with a bad CRC
    stats = board.stats
    assert stats.estops == 1 and stats.watchdog_trips == 1 and stats.rejected
    stats.rejected.clear()
    stats.estops = 0
    assert board.stats.rejected and board.stats.estops == 1


def test_only_ports_whose_descriptor_is_the_line_are_read_raw(
    board: tuple[VirtualArduino, VirtualArduinoServer],
) -> None:
    # The reader takes a tty's or a socket's bytes with os.read; any other port (loop://, or
    # spy:// and the like, which must see every byte) through pyserial's own read and write.
    _, server = board
    sock = serial.serial_for_url(server.url, timeout=0)
    loop = serial.serial_for_url("loop://", timeout=0)

    class Logging(type(sock)):  # type: ignore[misc]
        pass

    logging_port = Logging(server.url, timeout=0)
    try:
        assert raw_descriptor(sock) == sock.fileno()
        assert raw_descriptor(loop) is None
        assert raw_descriptor(logging_port) is None
    finally:
        for port in (sock, loop, logging_port):
            port.close()

