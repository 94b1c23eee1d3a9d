"""The world simulator's shell over MemoryBus and real TCP sockets on 127.0.0.1."""

from __future__ import annotations

import json
import math
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from convoy_runtime.bus import MemoryBus, MemoryNetwork, Received
from convoy_runtime.sim.world import WorldRunner, run_world
from convoy_runtime.sim.world_config import WorldSettings
from protocols import scip
from protocols.arduino_link import (
    Arm,
    FrameDecoder,
    Hello,
    ResetCause,
    SetWheels,
    Telemetry,
    encode_frame,
)
from protocols.keys import fleet_key, sim_control_key, sim_events_key, sim_truth_key
from protocols.messages import GroundTruth, SimAction, SimControl, SimEvent, SimEventKind
from tests.conftest import wait_until

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]

FLEET = "t"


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


class Board:
    """A minimal host for a virtual Arduino port: frames in, frames out."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=2.0)
        self.sock.settimeout(0.05)
        self.decoder = FrameDecoder()
        self.frames: list[object] = []
        self.seq = 0

    def send(self, frame: object) -> None:
        self.sock.sendall(encode_frame(frame, self.seq))  # type: ignore[arg-type]
        self.seq = (self.seq + 1) & 0xFF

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
        self.frames += [r.frame for r in self.decoder.feed(data)]
        return True

    def wait_for(self, kind: type, timeout_s: float = 2.0) -> object:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for frame in self.frames:
                if isinstance(frame, kind):
                    self.frames.remove(frame)
                    return frame
            if not self.pump():
                break
        raise AssertionError(f"no {kind.__name__} within {timeout_s} s")

    def closed_by_peer(self, timeout_s: float = 2.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if not self.pump():
                return True
        return False

    def close(self) -> None:
        self.sock.close()


def _drive(board: Board, seconds: float, left_mradps: int, right_mradps: int) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        board.send(SetWheels(left_mradps, right_mradps, 300))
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
    runner: WorldRunner, network: MemoryNetwork
) -> None:
    observer = MemoryBus("observer", network)
    truths: list[GroundTruth] = []
    observer.subscribe(sim_truth_key(FLEET, "r1"), GroundTruth,
                       lambda rx: truths.append(rx.msg))
    board = Board(_port(runner, "r1", "arduino"))
    try:
        hello = board.wait_for(Hello)
        assert isinstance(hello, Hello) and hello.reset_flags & ResetCause.EXTERNAL
        board.send(Arm())
        _drive(board, 1.0, 5000, 5000)  # 5 rad/s * 0.033 m = 0.165 m/s
        moving = runner.truth("r1")
        assert moving.pose.x_m > 4.08
        assert moving.twist.v_mps == pytest.approx(0.165, abs=0.02)
        board.frames.clear()
        telemetry = board.wait_for(Telemetry)
        assert isinstance(telemetry, Telemetry) and telemetry.left_count > 500
        # Commands stop: the board's watchdog (300 ms) stops the motors.
        stopped_at = time.monotonic()
        assert wait_until(lambda: board.pump() and abs(runner.truth("r1").twist.v_mps) < 1e-3,
                          timeout_s=2.0)
        # Watchdog 300 ms, then the motor lag (tau 50 ms) decays 0.165 m/s below 1 mm/s.
        assert time.monotonic() - stopped_at < 0.3 + 0.26 + 0.2
        assert not runner.arduino("r1").armed
        resting = runner.truth("r1").pose.x_m
        time.sleep(0.2)
        assert runner.truth("r1").pose.x_m == pytest.approx(resting, abs=1e-3)
    finally:
        board.close()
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
        assert wait_until(lambda: not runner.plugged("r2"), timeout_s=2.0)
        with pytest.raises(OSError):
            socket.create_connection(("127.0.0.1", port), timeout=1.0).close()
    finally:
        board.close()
    operator.publish(sim_control_key(FLEET), SimControl(action=SimAction.REPLUG, robot_id="r2"))
    assert wait_until(lambda: runner.plugged("r2"), timeout_s=2.0)
    board = Board(port)
    try:
        assert isinstance(board.wait_for(Hello), Hello)
    finally:
        board.close()
    # An order for a robot that does not exist is counted, not fatal.
    operator.publish(sim_control_key(FLEET), SimControl(action=SimAction.UNPLUG,
                                                        robot_id="ghost"))
    assert wait_until(lambda: runner.stats.controls_rejected == 1, timeout_s=2.0)
    assert runner.stats.controls_applied == 2


def test_reset_board_sends_a_new_hello(runner: WorldRunner) -> None:
    board = Board(_port(runner, "r1", "arduino"))
    try:
        board.wait_for(Hello)
        board.send(Arm())
        assert wait_until(lambda: runner.arduino("r1").armed, timeout_s=2.0)
        runner.reset_board("r1", "watchdog")
        hello = board.wait_for(Hello)
        assert isinstance(hello, Hello) and hello.reset_flags & ResetCause.WATCHDOG
        assert not runner.arduino("r1").armed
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
            board.send(Arm())
            _drive(board, 1.5, 6000, 6000)
        finally:
            board.close()
        assert world.stats.collisions == 1
    kinds = [e.kind for e in events]
    assert kinds.count(SimEventKind.COLLISION_WALL) == 1
    wall = next(e for e in events if e.kind is SimEventKind.COLLISION_WALL)
    assert wall.robots == ("r1",) and wall.x_m == pytest.approx(8.0)


def _scan(port: int) -> scip.ScanReply:
    sock = socket.create_connection(("127.0.0.1", port), timeout=2.0)
    try:
        sock.sendall(scip.build_md(start_step=44, end_step=725, num_scans=1))
        buffer = b""
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            buffer += sock.recv(65536)
            while (end := scip.find_reply_end(buffer)) >= 0:
                reply = scip.parse_reply(buffer[:end])
                buffer = buffer[end:]
                if reply.status == "99":
                    return scip.decode_scan(reply)
        raise AssertionError("no scan within 3 s")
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
