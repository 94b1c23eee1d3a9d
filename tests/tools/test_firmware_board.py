"""The firmware in simavr as a robot's board: conformance with the Python board, and the
board's promises measured in AVR cycles (see robots/firmware/README.md, docs/world.md)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from convoy_runtime.engine.bus.memory import MemoryBus
from convoy_runtime.engine.errors import ConfigError
from convoy_runtime.tools.sim.firmware_board import FirmwareBoard, FirmwareServer
from convoy_runtime.tools.sim.virtual_arduino import VirtualArduino, VirtualArduinoServer
from convoy_runtime.tools.sim.world_config import FirmwareSimSettings, SimRobot, WorldSettings
from convoy_runtime.tools.sim.world_runner import WorldRunner
from protocols.arduino_link import (
    Ack,
    Arm,
    Hello,
    Nack,
    NackStatus,
    ResetCause,
    SetParams,
    SetWheels,
    Telemetry,
    TelemetryFlags,
    encode_frame,
)
from protocols.keys import sim_events_key
from protocols.messages import SimEvent, SimEventKind
from tests.firmware_script import GAINS_Q8, LinkClient, raw_wire, run_conformance_script

pytestmark = [
    pytest.mark.timeout(120),
    pytest.mark.skipif(
        shutil.which("avr-gcc") is None or not Path("/usr/include/simavr/sim_avr.h").exists(),
        reason="needs gcc-avr, avr-libc and libsimavr-dev",
    ),
]


@pytest.fixture(scope="module")
def built() -> tuple[Path, Path, Path]:
    from convoy_runtime.tools.sim.firmware_board import build_firmware

    elf, bridge = build_firmware()
    test_elf, _ = build_firmware(test_hooks=True)
    return elf, test_elf, bridge


def test_python_and_firmware_boards_answer_the_same_script(built: tuple[Path, Path, Path]) -> None:
    elf, _, bridge = built
    python_board = VirtualArduino(ticks_per_rev=1440, boot_delay_s=0.3)
    with VirtualArduinoServer(python_board, self_step_hz=500) as server:
        expected = run_conformance_script(server.port)
    with FirmwareBoard(ticks_per_rev=1440, elf=elf, bridge=bridge) as board, \
            FirmwareServer(board) as server:
        got = run_conformance_script(server.port)
    assert [s["step"] for s in got] == [s["step"] for s in expected]
    # both begin every boot with a delimiter before HELLO
    assert all(s["delimiter_first"] for s in expected + got if "delimiter_first" in s)
    differences = [(e["step"], e, g) for e, g in zip(expected, got, strict=True) if e != g]
    assert not differences, "\n".join(f"{name}:\n  python   {e}\n  firmware {g}"
                                      for name, e, g in differences)


def _duty_zero_cycle(board: object, after_cycle: int) -> int | None:
    """The AVR cycle from which both duties are zero for good, after ``after_cycle``."""
    zero_at = None
    for event in board.events:  # type: ignore[attr-defined]
        if event.kind != "duty" or event.cycle < after_cycle:
            continue
        zero_at = event.cycle if event.value == (0.0, 0.0) else None
    return zero_at


def _ack_cycle(board: object, seq: int) -> int:
    for event in board.events:  # type: ignore[attr-defined]
        if event.kind == "frame" and isinstance(event.value.frame, Ack) \
                and event.value.frame.acked_seq == seq:
            return event.cycle
    raise AssertionError(f"no ACK of seq {seq}")


def test_firmware_stops_the_motors_within_the_ttl_and_latches_until_arm(
        built: tuple[Path, Path, Path]) -> None:
    elf, _, bridge = built
    with FirmwareBoard(ticks_per_rev=1440, elf=elf, bridge=bridge, record=True) as board, \
            FirmwareServer(board) as server:
        client = LinkClient(server.port)
        try:
            client.wait_for(Hello)
            client.send(SetParams(1440, *GAINS_Q8, 300))
            client.send(Arm())
            last = 0
            for _ in range(5):  # 0.5 s of commands at 10 Hz, each valid for the maximum
                last = client.send(SetWheels(4000, -4000, 300))
                time.sleep(0.1)
            left, right = board.motor_duties
            assert left > 0.0 > right, "the firmware drives the motors (left forward, right back)"
            time.sleep(0.5)
            freq = board.frequency_hz
            stop_cycle = _duty_zero_cycle(board, _ack_cycle(board, last))
            assert stop_cycle is not None, "the motors never stopped"
            ttl_stop_s = (stop_cycle - _ack_cycle(board, last)) / freq
            # the bridge samples the duty every 0.5 ms of AVR time
            assert ttl_stop_s <= 0.300 + 0.0005, f"motors at zero {ttl_stop_s * 1000:.1f} ms after"
            assert ttl_stop_s >= 0.290, f"stopped early: {ttl_stop_s * 1000:.1f} ms"
            assert board.watchdog_tripped and not board.armed
            # Latched: commands are refused and the motors stay off until ARM.
            answer = client.wait_answer(client.send(SetWheels(4000, 4000, 300)))
            assert isinstance(answer, Nack) and answer.status == NackStatus.NOT_ARMED
            time.sleep(0.05)
            assert board.motor_duties == (0.0, 0.0)
            client.send(Arm())
            answer = client.wait_answer(client.send(SetWheels(4000, 4000, 300)))
            assert isinstance(answer, Ack)
            time.sleep(0.05)
            assert board.motor_duties[0] > 0.0 and not board.watchdog_tripped
        finally:
            client.close()


def test_hardware_watchdog_resets_a_hung_main_loop(built: tuple[Path, Path, Path]) -> None:
    _, test_elf, bridge = built
    with FirmwareBoard(ticks_per_rev=1440, elf=test_elf, bridge=bridge, record=True) as board, \
            FirmwareServer(board) as server:
        client = LinkClient(server.port)
        try:
            client.wait_for(Hello)
            client.send(SetParams(1440, *GAINS_Q8, 300))
            client.send(Arm())
            for _ in range(3):
                client.send(SetWheels(3000, 3000, 300))
                time.sleep(0.05)
            assert board.motor_duties[0] > 0.0
            mark = client.mark()
            raw_mark = len(client.raw)
            boots = len([e for e in board.events if e.kind == "boot"])
            client.send_raw(raw_wire(0x7F, client.next_seq()))  # test build: hang the loop
            hello = client.wait_for(Hello, since=mark, timeout_s=2.0)
            assert hello.frame.reset_flags & ResetCause.WATCHDOG
            time.sleep(0.05)  # the bridge reports its counters every 10 ms
            assert board.stats.watchdog_resets == 1
            boot = [e for e in board.events if e.kind == "boot"][boots]
            assert boot.value & ResetCause.WATCHDOG
            # The hang began after the last frame the board sent before it: WDTO_120MS is
            # 2048 << 3 cycles of the 128 kHz watchdog oscillator, 128 ms.
            before = [e.cycle for e in board.events if e.kind == "frame" and e.cycle < boot.cycle]
            hang_to_reset_s = (boot.cycle - before[-1]) / board.frequency_hz
            assert 0.100 <= hang_to_reset_s <= 0.150, hang_to_reset_s
            # The reset stopped the motors (pins back to inputs) and the board is disarmed.
            assert board.motor_duties == (0.0, 0.0)
            time.sleep(0.1)
            flags = client.latest_flags(since=mark)
            assert flags & TelemetryFlags.HW_WATCHDOG_RESET and not flags & TelemetryFlags.ARMED
            # The reset cut the line mid-frame; the delimiter before HELLO ends the fragment.
            hello_at = bytes(client.raw).index(encode_frame(hello.frame, 0), raw_mark)
            assert client.raw[hello_at - 1] == 0
        finally:
            client.close()


def test_malformed_frames_are_counted_and_never_acted_on(built: tuple[Path, Path, Path]) -> None:
    elf, _, bridge = built
    with FirmwareBoard(ticks_per_rev=1440, elf=elf, bridge=bridge) as board, \
            FirmwareServer(board) as server:
        client = LinkClient(server.port)
        try:
            client.wait_for(Hello)
            client.send(SetParams(1440, *GAINS_Q8, 300))
            client.send(Arm())
            time.sleep(0.05)
            mark = client.mark()
            bad = [
                raw_wire(0x04, client.next_seq(), crc_delta=1),  # ESTOP, bad CRC
                raw_wire(0x01, client.next_seq(), b"\xa0\x0f\xa0\x0f\x2c\x01", crc_delta=-1),
                b"\x05\x01\x02\x00",  # COBS code past the end
                b"\x01" * 40 + b"\x00",  # oversized
                b"\x02\x05\x00",  # truncated
                raw_wire(0x06, client.next_seq()),  # unknown type
                raw_wire(0x03, client.next_seq(), b"\x01"),  # ARM with a payload
            ]
            for data in bad:
                client.send_raw(data)
            time.sleep(0.1)
            assert [type(f.frame) for f in client.since(mark)
                    if not isinstance(f.frame, Telemetry)] == []
            assert board.armed and not board.estop_latched
            assert board.motor_duties == (0.0, 0.0)  # the bad SET_WHEELS moved nothing
            counts = dict(zip(("none", "cobs", "truncated", "crc", "unknown_type", "length",
                               "oversized"), board.peek_symbol("link_rejected", 7), strict=True))
            assert counts == {"none": 0, "cobs": 1, "truncated": 1, "crc": 2,
                              "unknown_type": 1, "length": 1, "oversized": 1}
        finally:
            client.close()


def _world(board: str = "firmware", **firmware: object) -> WorldRunner:
    settings = WorldSettings(board="python", firmware=FirmwareSimSettings(**firmware),
                             robots=[SimRobot(id="r1", x_m=1.0, y_m=1.0, board=board)])
    return WorldRunner(settings, bus=MemoryBus())


def test_firmware_board_drives_the_simulated_robot_in_closed_loop() -> None:
    with _world() as runner:
        client = LinkClient(runner.ports["r1"]["arduino"])
        try:
            client.wait_for(Hello)
            client.send(SetParams(1440, *GAINS_Q8, 300))
            client.send(Arm())
            mark = client.mark()
            angles = []
            for i in range(14):  # 1.4 s: forward left, backward right (turning on the spot)
                client.send(SetWheels(5000, -3000, 250))
                time.sleep(0.1)
                if i in (7, 13):
                    angles.append((time.monotonic(), *runner.world.wheel_angles_rad("r1")))
            (t0, l0, r0), (t1, l1, r1) = angles
            # the firmware's PID holds the simulated motors at the setpoints (mean over 0.6 s)
            assert (l1 - l0) / (t1 - t0) == pytest.approx(5.0, rel=0.1)
            assert (r1 - r0) / (t1 - t0) == pytest.approx(-3.0, rel=0.1)
            telemetry = [f.frame for f in client.since(mark) if isinstance(f.frame, Telemetry)]
            first, last = telemetry[0], telemetry[-1]
            # the quadrature edges on D2/D4 and D3/D5 count with the wheels' true sign, at
            # 1440 counts a revolution
            rate_l = (last.left_count - first.left_count) / ((last.millis_ms - first.millis_ms) / 1e3)
            rate_r = (last.right_count - first.right_count) / ((last.millis_ms - first.millis_ms) / 1e3)
            assert rate_l > 0 > rate_r
            world_l, world_r = runner.world.encoder_counts("r1")
            assert last.left_count == pytest.approx(world_l, abs=0.1 * abs(world_l) + 20)
            assert last.right_count == pytest.approx(world_r, abs=0.1 * abs(world_r) + 20)
            assert last.left_pwm > 0 > last.right_pwm
        finally:
            client.close()
        assert runner.stats.board_faults == 0


def test_a_board_that_falls_behind_real_time_is_a_fault() -> None:
    events: list[SimEvent] = []
    with _world(max_lag_ms=50.0) as runner:
        runner._bus.subscribe(sim_events_key(runner.settings.fleet), SimEvent,
                              lambda r: events.append(r.msg))
        board = runner.arduino("r1")
        assert isinstance(board, FirmwareBoard)
        # Disarmed, motors off: a lag only delays its answers, it is no fault.
        os.kill(board.pid, signal.SIGSTOP)
        time.sleep(0.2)
        os.kill(board.pid, signal.SIGCONT)
        time.sleep(0.2)
        assert runner.plugged("r1") and runner.stats.board_faults == 0
        client = LinkClient(runner.ports["r1"]["arduino"])
        client.wait_for(Hello)
        client.send(SetParams(1440, *GAINS_Q8, 300))
        client.send(Arm())
        client.send(SetWheels(2000, 2000, 300))
        time.sleep(0.1)
        assert board.armed
        # A fresh command, so that it is still in force when the board stops (its ttl is 300
        # ms, the stop 0.2 s): on a loaded machine the one above could expire first, and a
        # board whose watchdog stopped the motors is rightly no fault.
        client.send(SetWheels(2000, 2000, 300))
        os.kill(board.pid, signal.SIGSTOP)  # armed and driving: the host cannot run it 0.2 s
        time.sleep(0.2)
        os.kill(board.pid, signal.SIGCONT)
        deadline = time.monotonic() + 3.0
        while runner.plugged("r1") and time.monotonic() < deadline:
            time.sleep(0.02)
        assert runner.stats.board_faults == 1
        assert not runner.plugged("r1")  # cut off: its port refuses connections
        assert [e.robots for e in events if e.kind == SimEventKind.BOARD_FAULT] == [("r1",)]
        assert runner.stats.board_max_lag_s > 0.05
        client.close()
        runner.replug("r1")  # a replug powers it up again, in real time
        time.sleep(0.3)
        assert runner.plugged("r1") and runner.stats.board_faults == 1


@pytest.mark.timeout(90)
def test_bench_firmware_prints_its_figures() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "convoy_runtime.cli", "bench", "firmware", "--hold", "1.5",
         "--json"], capture_output=True, text=True, timeout=80, check=False)
    assert result.returncode == 0, result.stdout + result.stderr
    figures = json.loads(result.stdout)
    assert 0 < figures["main_loop"]["mean_period_us"] <= figures["main_loop"]["max_period_us"]
    assert figures["main_loop"]["max_period_us"] < 2000  # idles until the 1 kHz tick at most
    assert 290 <= figures["ttl_stop_ms"] <= 300.5
    for side in ("left", "right"):
        step = figures["pid_step"][side]
        assert step["rise_time_ms"] is not None and 0 < step["rise_time_ms"] < 500
        assert abs(step["steady_error_pct"]) < 10
    assert 50 < figures["uart"]["margin_pct"] < 100
    assert 0 < figures["memory"]["flash_bytes"] <= 0.75 * 32768
    assert 0 < figures["memory"]["ram_bytes"] <= 0.6 * 2048


def test_board_settings_select_per_robot_and_refuse_bad_values(tmp_path: Path) -> None:
    settings = WorldSettings(board="firmware", robots=[
        SimRobot(id="r1", x_m=1.0, y_m=1.0), SimRobot(id="r2", x_m=2.0, y_m=1.0, board="python")])
    assert [settings.board_of(r) for r in settings.robots] == ["firmware", "python"]
    assert WorldSettings().board == "python"  # the fast default
    with pytest.raises(ValueError, match="board"):
        WorldSettings(board="arduino")
    missing = tmp_path / "nope.elf"
    with pytest.raises(ConfigError, match=str(missing)):
        WorldRunner(WorldSettings(board="firmware", firmware=FirmwareSimSettings(
            elf=str(missing)), robots=[SimRobot(id="r1", x_m=1.0, y_m=1.0)]), bus=MemoryBus())


def test_a_misplaced_robot_leaves_no_bridge_running() -> None:
    before = _bridges()
    with pytest.raises(ConfigError, match="overlaps"):
        WorldRunner(WorldSettings(board="firmware", robots=[
            SimRobot(id="r1", x_m=1.0, y_m=1.0), SimRobot(id="r2", x_m=1.05, y_m=1.0)]),
            bus=MemoryBus())
    deadline = time.monotonic() + 3.0
    while _bridges() - before and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _bridges() - before


def _bridges() -> set[int]:
    """Pids of this process's board bridges."""
    pids = set()
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
                cmd = (entry / "cmdline").read_bytes()
            except OSError:
                continue
            if b"board_bridge" in cmd and int(stat.rsplit(")", 1)[1].split()[1]) == os.getpid():
                pids.add(int(entry.name))
    return pids


def test_bridge_runs_at_the_priority_asked(built: tuple[Path, Path, Path]) -> None:
    elf, _, bridge = built
    # A positive nice needs no privilege; the world asks for -10 (CAP_SYS_NICE) by default.
    with FirmwareBoard(ticks_per_rev=1440, elf=elf, bridge=bridge, nice=5) as board:
        assert os.getpriority(os.PRIO_PROCESS, board.pid) == 5
    assert FirmwareSimSettings().nice == -10
