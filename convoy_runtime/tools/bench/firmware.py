"""``convoy bench firmware``: the Uno firmware measured in simavr, on the world's motor model.

Set-up: one simulated robot's physics (:class:`~convoy_runtime.tools.sim.world.World`, one robot,
stepped every 5 ms on the wall clock in this process) and its board, the firmware ELF in the
board bridge with main-loop profiling on. The host side is this module, which writes frames
straight into the board's UART as the agent would (SET_PARAMS with the host's default gains,
ARM, SET_WHEELS at 20 Hz). The board's own figures (main loop, TTL stop, UART) are counted in AVR
cycles of the simulated 16 MHz clock; the step response is timed on the physics' clock, which
runs in step with it (both paced to real time).

Figures:

``main_loop``
    passes through the main loop (executed WDR instructions): mean period, its standard
    deviation (jitter) and the longest pass, while the robot drives.
``pid_step``
    the wheel-speed PID's response to a setpoint step from rest on the simulated motor (first
    order lag ``motor_time_constant_s``, limits of ``[dynamics]``): rise time 10 → 90 %,
    overshoot, steady-state error (mean over the last 0.5 s of the step) and ripple there.
``ttl_stop_ms``
    from the ACK of the last SET_WHEELS to both motors at zero duty, commands valid 300 ms.
``uart``
    bytes a second each way during the drive, against the capacity of 115200 baud 8N1
    (11520 B/s), and the margin left on the busier direction.
``memory``
    flash (.text + .data) and static RAM (.data + .bss + .noinit) of the ELF.
``bridge_cpu_pct``
    the CPU the board bridge used during the drive, in percent of one core (what one firmware
    board costs the machine that simulates it).
"""

from __future__ import annotations

import math
import os
import statistics
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

from convoy_runtime.engine.errors import DeviceError
from convoy_runtime.tools.sim.firmware_board import FirmwareBoard, build_firmware
from convoy_runtime.tools.sim.world import RobotParams, World
from protocols.arduino_link import Ack, Arm, ReceivedFrame, SetParams, SetWheels, encode_frame

__all__ = ["print_firmware_bench", "run_firmware_bench"]

BAUD = 115200
UART_CAPACITY_BPS = BAUD / 10
"""Bytes a second of 8N1 at the link's baud rate."""
GAINS_Q8 = (20 * 256, 40 * 256, 0, 25 * 256)
"""The host's default PID gains (robots/arduino.py PidGains), Q8.8."""
DT_S = 0.005


class _Rig:
    """One robot's physics and its firmware board, stepped on the wall clock."""

    def __init__(self, board: FirmwareBoard, params: RobotParams) -> None:
        self.board = board
        self.world = World()
        self.world.add_robot("r", x_m=0.0, y_m=0.0, params=params)
        self.samples: list[tuple[float, float, float]] = []
        """(simulated s, left wheel rad/s, right wheel rad/s) after each physics step."""
        self._stop = threading.Event()
        self._seq = 0
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        world, board = self.world, self.board
        next_s = time.monotonic()
        last_s = next_s
        while not self._stop.is_set():
            next_s += DT_S
            delay = next_s - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            now = time.monotonic()
            step = min(now - last_s, 0.05)
            last_s = now
            world.set_wheel_setpoints("r", *board.wheel_setpoints_radps)
            world.step(step)
            board.set_wheel_angles(*world.wheel_angles_rad("r"), DT_S)
            left, right = world.wheel_speeds_radps("r")
            self.samples.append((world.sim_time_s, left, right))

    def send(self, frame: Any) -> int:
        seq = self._seq
        self._seq = (self._seq + 1) & 0xFF
        self.board.receive(encode_frame(frame, seq), 0.0)
        return seq

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)


def _ack_cycle(board: FirmwareBoard, seq: int) -> int | None:
    for event in board.events:
        value = event.value
        if isinstance(value, ReceivedFrame) and isinstance(value.frame, Ack) \
                and value.frame.acked_seq == seq:
            return event.cycle
    return None


def _cpu_s(pid: int) -> float:
    """User + system CPU time of process ``pid`` (Linux /proc), seconds; 0 if unknown."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _memory(elf: Path) -> dict[str, int]:
    try:
        out = subprocess.run(["avr-size", "-A", str(elf)], capture_output=True, text=True,
                             timeout=30, check=True).stdout
    except (OSError, subprocess.SubprocessError) as exc:
        raise DeviceError(f"avr-size failed on {elf}: {exc}") from None
    sizes = {}
    for line in out.splitlines():
        parts = line.split()
        if len(parts) >= 2 and parts[0].startswith(".") and parts[1].isdigit():
            sizes[parts[0]] = int(parts[1])
    flash = sizes.get(".text", 0) + sizes.get(".data", 0)
    ram = sizes.get(".data", 0) + sizes.get(".bss", 0) + sizes.get(".noinit", 0)
    return {"flash_bytes": flash, "flash_total": 32768, "ram_bytes": ram, "ram_total": 2048}


def _step_response(samples: list[tuple[float, float]], t0: float, target: float,
                   hold_s: float) -> dict[str, float | None]:
    window = [(t - t0, w) for t, w in samples if t0 <= t <= t0 + hold_s]
    if not window:
        return {"rise_time_ms": None, "overshoot_pct": None, "steady_error_pct": None,
                "ripple_radps": None}
    t10 = next((t for t, w in window if w >= 0.1 * target), None)
    t90 = next((t for t, w in window if w >= 0.9 * target), None)
    peak = max(w for _, w in window)
    tail = [w for t, w in window if t >= hold_s - 0.5]
    mean_tail = statistics.fmean(tail) if tail else math.nan
    return {
        "rise_time_ms": None if t10 is None or t90 is None else round((t90 - t10) * 1000, 1),
        "overshoot_pct": round(max(0.0, peak - target) / target * 100, 1),
        "steady_error_pct": round((mean_tail - target) / target * 100, 2),
        "ripple_radps": round(statistics.pstdev(tail), 3) if len(tail) > 1 else None,
    }


def run_firmware_bench(*, step_radps: float = 6.0, hold_s: float = 2.0) -> dict[str, Any]:
    """Run the measurements; returns the figures (see the module docstring).

    Raises:
        DeviceError: the firmware or the bridge cannot be built or started.
    """
    if not 0 < step_radps <= 10:
        raise ValueError(f"step_radps must be in (0, 10], got {step_radps}")
    elf, bridge = build_firmware()
    params = RobotParams()
    board = FirmwareBoard(ticks_per_rev=params.ticks_per_rev, elf=elf, bridge=bridge,
                          boot_delay_s=0.0, profile=True, record=True)
    rig = _Rig(board, params)
    try:
        time.sleep(0.3)  # boot: HELLO and the first telemetry
        rig.send(SetParams(params.ticks_per_rev, *GAINS_Q8, 300))
        rig.send(Arm())
        time.sleep(0.1)
        stats0 = board.stats
        cpu0, wall0 = _cpu_s(board.pid), time.monotonic()
        t_step = rig.world.sim_time_s
        last = 0
        end = time.monotonic() + hold_s
        while time.monotonic() < end:  # the agent's 20 Hz, each command valid 300 ms
            last = rig.send(SetWheels(round(step_radps * 1000), round(step_radps * 1000), 300))
            time.sleep(0.05)
        stats1 = board.stats
        cpu_pct = 100.0 * (_cpu_s(board.pid) - cpu0) / (time.monotonic() - wall0)
        profile = board.profile()
        time.sleep(0.5)  # silence: the motor watchdog stops the motors
        ack = _ack_cycle(board, last)
        stop = None
        if ack is not None:
            for event in board.events:
                if event.kind == "duty" and event.cycle >= ack:
                    stop = event.cycle if event.value == (0.0, 0.0) else None
        drive_s = (stats1.avr_cycles - stats0.avr_cycles) / board.frequency_hz
        left = [(t, w) for t, w, _ in rig.samples]
        right = [(t, w) for t, _, w in rig.samples]
        freq = board.frequency_hz
        out_bps = (stats1.bytes_out - stats0.bytes_out) / drive_s
        in_bps = (stats1.bytes_in - stats0.bytes_in) / drive_s
        return {
            "elf": str(elf),
            "main_loop": {
                "passes": profile.passes,
                "mean_period_us": round(profile.mean_cycles / freq * 1e6, 1),
                "jitter_us": round(profile.std_cycles / freq * 1e6, 1),
                "min_period_us": round(profile.min_cycles / freq * 1e6, 1),
                "max_period_us": round(profile.max_cycles / freq * 1e6, 1),
            },
            "pid_step": {"setpoint_radps": step_radps,
                         "left": _step_response(left, t_step, step_radps, hold_s),
                         "right": _step_response(right, t_step, step_radps, hold_s)},
            "ttl_stop_ms": None if ack is None or stop is None
            else round((stop - ack) / freq * 1000, 1),
            "uart": {
                "baud": BAUD,
                "capacity_Bps": UART_CAPACITY_BPS,
                "board_to_host_Bps": round(out_bps),
                "host_to_board_Bps": round(in_bps),
                "margin_pct": round((1 - max(out_bps, in_bps) / UART_CAPACITY_BPS) * 100, 1),
            },
            "memory": _memory(elf),
            "bridge_max_lag_ms": round(board.stats.max_lag_s * 1000, 1),
            "bridge_cpu_pct": round(cpu_pct, 1),
        }
    finally:
        rig.close()
        board.close()


def print_firmware_bench(result: dict[str, Any]) -> None:
    """Print the figures as a table."""
    from rich.console import Console
    from rich.table import Table

    table = Table(title="convoy bench firmware (AVR cycles of the simulated 16 MHz clock)")
    table.add_column("figure")
    table.add_column("value")
    loop = result["main_loop"]
    table.add_row("main loop period (mean ± jitter)",
                  f"{loop['mean_period_us']} ± {loop['jitter_us']} µs "
                  f"(min {loop['min_period_us']}, max {loop['max_period_us']} µs)")
    step = result["pid_step"]
    for side in ("left", "right"):
        s = step[side]
        table.add_row(f"PID step 0 → {step['setpoint_radps']} rad/s, {side}",
                      f"rise {s['rise_time_ms']} ms, overshoot {s['overshoot_pct']} %, "
                      f"steady-state error {s['steady_error_pct']} % (ripple "
                      f"{s['ripple_radps']} rad/s)")
    table.add_row("TTL stop (ACK of the last command → zero duty)",
                  f"{result['ttl_stop_ms']} ms (promise ≤ 300 ms)")
    uart = result["uart"]
    table.add_row(f"UART at {uart['baud']} baud",
                  f"board→host {uart['board_to_host_Bps']} B/s, host→board "
                  f"{uart['host_to_board_Bps']} B/s of {uart['capacity_Bps']:.0f} B/s: "
                  f"margin {uart['margin_pct']} %")
    mem = result["memory"]
    table.add_row("flash / RAM",
                  f"{mem['flash_bytes']} of {mem['flash_total']} B "
                  f"({100 * mem['flash_bytes'] / mem['flash_total']:.1f} %) / "
                  f"{mem['ram_bytes']} of {mem['ram_total']} B "
                  f"({100 * mem['ram_bytes'] / mem['ram_total']:.1f} %)")
    table.add_row("bridge's worst lag behind real time", f"{result['bridge_max_lag_ms']} ms")
    table.add_row("bridge CPU while driving (main-loop profiling on)",
                  f"{result['bridge_cpu_pct']} % of a core")
    Console().print(table)
