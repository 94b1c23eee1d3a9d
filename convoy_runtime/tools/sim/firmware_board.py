"""A simulated robot's Arduino that runs the real firmware: the ELF of ``robots/firmware`` in
simavr, through the board bridge (``robots/firmware/bridge/board_bridge.c``).

:class:`FirmwareBoard` has the interface the world and :class:`~convoy_runtime.tools.sim.
virtual_arduino.VirtualArduinoServer` use of a :class:`~convoy_runtime.tools.sim.virtual_arduino.
VirtualArduino` (``receive``, ``step``, ``reset``, ``set_output_sink``, the state properties),
so the same TCP server, DTR reset on connect, unplug and replug serve either board. What
differs is what the world exchanges with it each physics step: instead of reading wheel
setpoints it reads the **motor duties** the firmware drives (Timer1 PWM on D9/D10 and the
H-bridge direction pins), and instead of writing encoder counts it writes the **wheel angles**,
from which the bridge makes the quadrature edges the firmware counts.

Why a separate C process and not simavr through ctypes: the AVR must run 16 million cycles a
second, each one a call into simavr; a C loop does that at a fraction of a core, paces itself
to the wall clock with nanosecond sleeps, and cannot be held up by Python's GIL or the world's
physics thread. The world talks to it over a socketpair in small binary messages.

The board's state as the host sees it (armed, watchdog tripped, ESTOP, reset cause) is read from
the frames the firmware sends (HELLO and TELEMETRY), not from inside the AVR; the properties
that show it, and the output sink, are those of every simulated board
(:class:`~convoy_runtime.tools.sim.board_host.BoardHostSide`).

Size: The host side of the board bridge in one module: building the ELF, running the bridge
process and the byte protocol with it are one life cycle.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import struct
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import robots
from convoy_runtime.engine.errors import ConfigError, DeviceError
from convoy_runtime.tools.sim.board_host import BoardHostSide, BoardStats
from convoy_runtime.tools.sim.net import TcpEndpoint
from protocols.arduino_link import (
    Ack,
    FrameDecoder,
    Hello,
    Nack,
    ResetCause,
    Telemetry,
    TelemetryFlags,
    cobs_encode,
    crc16_ccitt_false,
)

__all__ = [
    "FIRMWARE_DIR",
    "TEST_HANG_TYPE",
    "FirmwareBoard",
    "FirmwareBoardStats",
    "FirmwareProfile",
    "FirmwareServer",
    "build_firmware",
]

log = logging.getLogger(__name__)

FIRMWARE_DIR = Path(robots.__file__).resolve().parent / "firmware"
"""The firmware's sources and Makefile."""

_RESET_MCUSR = {
    "power_on": ResetCause.POWER_ON,
    "external": ResetCause.EXTERNAL,
    "brown_out": ResetCause.BROWN_OUT,
    "watchdog": ResetCause.WATCHDOG,
}

_STATE = struct.Struct("<QqqffIIBQQ")
_PROFILE = struct.Struct("<QQQddQ")
_BOOT = struct.Struct("<QB")

_MAX_PENDING = 65536

TEST_HANG_TYPE = 0x7F
"""Frame type the test build (``make test-elf``) hangs its main loop on; the release build
rejects it as ``unknown_type``."""

_build_lock = threading.Lock()


def build_firmware(*, test_hooks: bool = False, build_dir: Path | None = None) -> tuple[Path, Path]:
    """Build (incrementally, with ``make``) the firmware ELF and the board bridge.

    Args:
        test_hooks: build the test firmware (``make test-elf``: a frame that hangs the main
            loop, for the watchdog test) instead of the one that is flashed.
        build_dir: make's ``BUILD`` directory (default ``robots/firmware/build``).

    Returns:
        (elf, bridge) paths.

    Raises:
        DeviceError: ``make`` failed (avr-gcc, avr-libc or libsimavr-dev missing); the message
            carries make's output.
    """
    build = build_dir or FIRMWARE_DIR / "build"
    targets = ["bridge", "test-elf"] if test_hooks else ["bridge"]
    with _build_lock:
        try:
            result = subprocess.run(
                ["make", "-s", "-C", str(FIRMWARE_DIR), f"BUILD={build}", *targets],
                capture_output=True, text=True, timeout=300, check=False,
            )
        except (OSError, subprocess.TimeoutExpired) as exc:
            raise DeviceError(f"cannot build the firmware board: {exc}") from None
    if result.returncode != 0:
        raise DeviceError(
            "building the firmware and its board bridge failed (needs gcc-avr, avr-libc, "
            f"libsimavr-dev): {(result.stdout + result.stderr).strip()[-2000:]}"
        )
    elf = build / "test" / "convoy_firmware.elf" if test_hooks else build / "convoy_firmware.elf"
    return elf, build / "host" / "board_bridge"


def symbol_address(elf: Path, name: str) -> int:
    """The data-space address of a RAM symbol of the firmware (``avr-nm``).

    Raises:
        ConfigError: no such symbol, or avr-nm is missing.
    """
    try:
        out = subprocess.run(["avr-nm", str(elf)], capture_output=True, text=True, timeout=30,
                             check=True).stdout
    except (OSError, subprocess.SubprocessError) as exc:
        raise ConfigError(f"cannot read the symbols of {elf}: {exc}") from None
    for line in out.splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[2] == name:
            # avr-nm shows RAM addresses offset by 0x800000
            return int(parts[0], 16) & 0xFFFF
    raise ConfigError(f"{elf} has no symbol {name!r}")


@dataclass
class FirmwareBoardStats(BoardStats):
    """Counters of a firmware board since its bridge started (``boots`` counts the AVR's
    watchdog resets too; ``watchdog_trips`` are read from telemetry, WATCHDOG_TRIPPED rising)."""

    watchdog_resets: int = 0
    """Resets by the AVR's hardware watchdog."""
    bytes_in: int = 0
    """Bytes the AVR's UART received."""
    bytes_out: int = 0
    """Bytes the AVR's UART sent."""
    avr_cycles: int = 0
    """AVR cycles simulated so far."""
    lag_s: float = 0.0
    """How far the AVR's clock is behind the wall clock now (s)."""
    max_lag_s: float = 0.0
    """The worst lag so far (s)."""


@dataclass(frozen=True)
class FirmwareProfile:
    """Main-loop passes, measured in AVR cycles between executed WDR instructions."""

    passes: int
    min_cycles: int
    max_cycles: int
    mean_cycles: float
    std_cycles: float
    avr_cycles: int


@dataclass(frozen=True)
class BoardEvent:
    """Something the board did, stamped with the AVR cycle (for tests and the bench)."""

    cycle: int
    kind: str
    """``"frame"`` (a frame the board sent), ``"duty"`` (motor duties changed), ``"boot"``."""
    value: object


class FirmwareBoard(BoardHostSide[FirmwareBoardStats]):
    """The firmware in simavr as a simulated robot's board.

    Args:
        ticks_per_rev: encoder counts per wheel revolution as the firmware counts them (both
            edges of channel A); the bridge emits edges at this resolution.
        boot_delay_s: the bootloader's wait after a reset (DTR, replug) before the firmware
            starts; received bytes are lost meanwhile, as on an Uno.
        elf, bridge: the firmware and the bridge (default: built by :func:`build_firmware`).
        baud: the link's baud rate (10 bit times a byte).
        profile: count main-loop passes (costs a little CPU; for ``convoy bench firmware``).
        record: keep :attr:`events` (frames, duty changes, boots with their AVR cycle).
        full_duty_speed_radps: the motor's no-load wheel speed at 100 % duty; scales
            :attr:`wheel_setpoints_radps`, what the world's motor model is driven towards.
        nice: scheduling priority asked for the bridge (``setpriority``); a negative value
            needs CAP_SYS_NICE and is skipped, with a log line, where it is refused.
    """

    def __init__(
        self,
        *,
        ticks_per_rev: int,
        boot_delay_s: float = 0.3,
        elf: Path | None = None,
        bridge: Path | None = None,
        baud: int = 115200,
        profile: bool = False,
        record: bool = False,
        full_duty_speed_radps: float = 10.2,
        nice: int = 0,
    ) -> None:
        if ticks_per_rev <= 0:
            raise ValueError(f"ticks_per_rev must be positive, got {ticks_per_rev}")
        if boot_delay_s < 0:
            raise ValueError(f"boot_delay_s must be >= 0, got {boot_delay_s}")
        if elf is None or bridge is None:
            built_elf, built_bridge = build_firmware()
            elf = elf or built_elf
            bridge = bridge or built_bridge
        for what, path in (("firmware ELF", elf), ("board bridge", bridge)):
            if not Path(path).is_file():
                raise ConfigError(f"{what} {path} does not exist (make -C robots/firmware bridge)")
        if full_duty_speed_radps <= 0:
            raise ValueError(f"full_duty_speed_radps must be positive, got {full_duty_speed_radps}")
        self.elf = Path(elf)
        self._full_duty_speed_radps = full_duty_speed_radps
        self._lock = threading.RLock()
        self._send_lock = threading.Lock()
        self._boot_delay_s = boot_delay_s
        self._record = record
        self.events: list[BoardEvent] = []
        self._sink: Callable[[bytes], None] | None = None
        self._out = bytearray()
        self._decoder = FrameDecoder()
        self._stats = FirmwareBoardStats()
        self._freq = 16_000_000
        self._duties = (0.0, 0.0)
        self._driving_lag_peak_s = 0.0
        """The largest lag a state report gave while the motors were driven, since
        :meth:`take_driving_lag_peak` last read it."""
        self._powered = True
        self._booting = False
        self._now_s: float | None = None
        self._last_angles: tuple[float, float] | None = None
        self._flags = TelemetryFlags(0)
        self._reset_flags = int(ResetCause.POWER_ON)
        self._booted = False
        self._replies: dict[str, list[bytes]] = {"k": [], "g": [], "l": [], "x": [], "d": []}
        self._served = False
        self.connections = 0
        """Clients the bridge's own TCP port accepted (see :class:`FirmwareServer`)."""
        self._client_connected = False
        self._reply_cv = threading.Condition(self._lock)
        self._closed = False
        parent, child = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
        self._sock = parent
        command = [str(bridge), "--elf", str(elf), "--fd", str(child.fileno()),
                   "--ticks-per-rev", str(ticks_per_rev), "--baud", str(baud)]
        if profile:
            command.append("--profile")
        try:
            self._proc = subprocess.Popen(
                command, pass_fds=(child.fileno(),), stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
            )
        except OSError as exc:
            parent.close()
            raise DeviceError(f"cannot start the board bridge {bridge}: {exc}") from None
        finally:
            child.close()
        if nice:
            try:
                os.setpriority(os.PRIO_PROCESS, self._proc.pid, nice)
            except OSError as exc:
                log.info("board bridge keeps its priority (nice %d refused: %s)", nice,
                         exc.strerror)
        self._ready = threading.Event()
        self._reader = threading.Thread(target=self._read_loop, name="firmware-board",
                                        daemon=True)
        self._reader.start()
        if not self._ready.wait(10.0):
            err = self._stderr_tail()
            self.close()
            raise DeviceError(f"the board bridge did not start: {err}")

    # -- bridge I/O ---------------------------------------------------------------------------

    def _send(self, kind: str, payload: bytes = b"") -> None:
        msg = struct.pack("<BH", ord(kind), len(payload)) + payload
        # One writer at a time (the world's physics thread and the server thread both send);
        # a send to a bridge that is gone fails, and the reader thread reports its exit.
        with self._send_lock, contextlib.suppress(OSError):
            self._sock.sendall(msg)

    def _stderr_tail(self) -> str:
        if self._proc.poll() is None or self._proc.stderr is None:
            return "(still running)"
        with contextlib.suppress(OSError, ValueError):
            return self._proc.stderr.read().decode(errors="replace").strip()[-500:]
        return ""

    def _read_loop(self) -> None:
        buf = bytearray()
        while True:
            try:
                data = self._sock.recv(65536)
            except OSError:
                data = b""
            if not data:
                break
            buf += data
            at = 0
            while len(buf) - at >= 3:
                kind, length = buf[at], buf[at + 1] | (buf[at + 2] << 8)
                if len(buf) - at < 3 + length:
                    break
                self._on_message(chr(kind), bytes(buf[at + 3:at + 3 + length]))
                at += 3 + length
            del buf[:at]
        if not self._closed:
            log.error("board bridge exited (rc %s): %s", self._proc.poll(), self._stderr_tail())
        with self._lock:
            self._duties = (0.0, 0.0)
            self._reply_cv.notify_all()

    def _on_message(self, kind: str, payload: bytes) -> None:
        with self._lock:
            if kind == "u":
                (cycle,) = struct.unpack_from("<Q", payload)
                data = payload[8:]
                self._on_output(cycle, data)
            elif kind == "s":
                (cycle, lag, max_lag, left, right, boots, wdt, flags, b_in,
                 b_out) = _STATE.unpack(payload)
                st = self._stats
                st.avr_cycles = cycle
                st.lag_s = lag / 1e9
                st.max_lag_s = max_lag / 1e9
                st.boots = boots
                st.watchdog_resets = wdt
                st.bytes_in = b_in
                st.bytes_out = b_out
                self._powered = bool(flags & 1)
                self._booting = bool(flags & 2)
                if (left, right) != self._duties and self._record:
                    self.events.append(BoardEvent(cycle, "duty", (left, right)))
                self._duties = (left, right)
                if self._powered and (left, right) != (0.0, 0.0):
                    self._driving_lag_peak_s = max(self._driving_lag_peak_s, st.lag_s)
            elif kind == "b":
                cycle, mcusr = _BOOT.unpack(payload)
                self._decoder.reset()
                if self._record:
                    self.events.append(BoardEvent(cycle, "boot", mcusr))
            elif kind == "Y":
                (self._freq,) = struct.unpack("<I", payload)
                self._ready.set()
            elif kind == "c":
                self.connections, connected = struct.unpack("<IB", payload)
                self._client_connected = bool(connected)
            elif kind in self._replies:
                self._replies[kind].append(payload)
                self._reply_cv.notify_all()

    def _on_output(self, cycle: int, data: bytes) -> None:
        for received in self._decoder.feed(data):
            frame = received.frame
            if isinstance(frame, Telemetry):
                flags = TelemetryFlags(frame.flags)
                if (flags & TelemetryFlags.WATCHDOG_TRIPPED
                        and not self._flags & TelemetryFlags.WATCHDOG_TRIPPED):
                    self._stats.watchdog_trips += 1
                self._flags = flags
                self._stats.telemetry_sent += 1
            elif isinstance(frame, Hello):
                self._booted = True
                self._reset_flags = frame.reset_flags
                self._flags = TelemetryFlags(0)
            elif isinstance(frame, Ack):
                self._stats.acks_sent += 1
            elif isinstance(frame, Nack):
                self._stats.nacks_sent += 1
            if self._record:
                self.events.append(BoardEvent(cycle, "frame", received))
        self._stats.rejected = dict(self._decoder.rejected)
        if self._served:
            return  # the bridge wrote these bytes to its client itself
        if self._sink is not None:
            self._sink(data)
        else:
            self._out += data
            if len(self._out) > _MAX_PENDING:  # nobody reads: a UART never waits
                del self._out[:len(self._out) - _MAX_PENDING]

    # -- the VirtualArduino interface ------------------------------------------------------

    def receive(self, data: bytes, now_s: float) -> None:
        """Bytes from the host: the bridge feeds them to the UART at the link's baud rate."""
        with self._lock:
            self._now_s = now_s
        for at in range(0, len(data), 4096):
            self._send("U", data[at:at + 4096])

    def step(self, now_s: float) -> bytes:
        """Note the simulation time; return the board's output no sink took."""
        with self._lock:
            self._now_s = now_s
            out = bytes(self._out)
            self._out.clear()
            return out

    def reset(self, cause: str = "external") -> None:
        """Reset the MCU with ``cause`` in MCUSR; the firmware starts after the bootloader's
        wait (``boot_delay_s``). ``"power_on"`` also powers an unpowered board up."""
        try:
            mcusr = _RESET_MCUSR[cause]
        except KeyError:
            raise ValueError(f"unknown reset cause {cause!r}") from None
        with self._lock:
            self._booted = False
            self._flags = TelemetryFlags(0)
            self._out.clear()
            self._powered = True
            self._booting = True
            self._duties = (0.0, 0.0)
        self._send("R", struct.pack("<BI", int(mcusr), round(self._boot_delay_s * 1000)))

    def power_off(self) -> None:
        """Cut the board's power (unplugged USB): the AVR stops, the motors are off."""
        with self._lock:
            self._powered = False
            self._duties = (0.0, 0.0)
            self._booted = False
        self._send("P")

    def hang_main_loop(self) -> None:
        """Send the test build's hang frame into the UART (a delimiter first ends any frame
        the host is sending): its main loop stops feeding the hardware watchdog, which resets
        the MCU about 128 ms later. The release firmware ignores the frame."""
        raw = bytes([TEST_HANG_TYPE, 0])
        wire = cobs_encode(raw + crc16_ccitt_false(raw).to_bytes(2, "little")) + b"\x00"
        self._send("U", b"\x00" + wire)

    # -- what the world exchanges each step --------------------------------------------------

    @property
    def motor_duties(self) -> tuple[float, float]:
        """(left, right) signed duty the H-bridges apply, -1..1 (0 when unpowered or off)."""
        with self._lock:
            if not self._powered:
                return (0.0, 0.0)
            return self._duties

    @property
    def wheel_setpoints_radps(self) -> tuple[float, float]:
        """(left, right) wheel speed the motors are driven towards, rad/s: each duty times the
        no-load speed at full duty (the world's motor lag and limits apply on top)."""
        left, right = self.motor_duties
        return (left * self._full_duty_speed_radps, right * self._full_duty_speed_radps)

    def set_wheel_angles(self, left_rad: float, right_rad: float, span_s: float) -> None:
        """The wheels' cumulative angles now (forward positive); the bridge spreads the encoder
        edges up to them over ``span_s`` (the time to the next update)."""
        angles = (float(left_rad), float(right_rad))
        if angles == self._last_angles:
            return
        self._last_angles = angles
        self._send("E", struct.pack("<ddf", angles[0], angles[1], max(span_s, 1e-4)))

    # -- state, as the host sees it (now_s, booted, armed, ...: BoardHostSide) ---------------

    def _host_flags(self) -> TelemetryFlags:
        return self._flags

    @property
    def reset_flags(self) -> int:
        """The reset cause the last HELLO reported."""
        with self._lock:
            return self._reset_flags

    @property
    def frequency_hz(self) -> int:
        return self._freq

    @property
    def lag_s(self) -> float:
        """How far the AVR's clock is behind the wall clock (s)."""
        with self._lock:
            return self._stats.lag_s

    def take_driving_lag_peak(self) -> float:
        """The largest lag reported while the board drove its motors since the last call (s),
        then 0 again. After a stall the host may read the bridge's reports in one burst, and
        ``lag_s`` then already shows the board caught up: the peak is what a check between
        two reads must judge."""
        with self._lock:
            peak, self._driving_lag_peak_s = self._driving_lag_peak_s, 0.0
            return peak

    @property
    def pid(self) -> int:
        """The bridge's process id."""
        return self._proc.pid

    @property
    def alive(self) -> bool:
        """The bridge process runs."""
        return self._proc.poll() is None

    # -- inspection ----------------------------------------------------------------------------

    def _request(self, kind: str, payload: bytes, reply: str, timeout_s: float) -> bytes:
        with self._lock:
            self._replies[reply].clear()
            self._send(kind, payload)
            deadline = time.monotonic() + timeout_s
            while not self._replies[reply]:
                left = deadline - time.monotonic()
                if left <= 0 or not self.alive:
                    raise DeviceError(f"the board bridge did not answer {kind!r}")
                self._reply_cv.wait(left)
            return self._replies[reply].pop(0)

    def listen(self, host: str, port: int, *, timeout_s: float = 5.0) -> int:
        """Have the bridge serve the board's TCP port itself (see :class:`FirmwareServer`).

        Returns:
            The port bound.

        Raises:
            DeviceError: the port cannot be bound (the message names it and why).
        """
        payload = struct.pack("<HI", port, round(self._boot_delay_s * 1000)) + host.encode()
        reply = self._request("L", payload, "l", timeout_s)
        (bound,) = struct.unpack("<i", reply)
        if bound < 0:
            raise DeviceError(f"the firmware board cannot listen on {host}:{port}: "
                              f"{os.strerror(-bound)}")
        with self._lock:
            self._served = True
        return bound

    def unlisten(self, *, timeout_s: float = 5.0) -> None:
        """Close the served port and its client (the device vanishes)."""
        self._request("X", b"", "x", timeout_s)
        with self._lock:
            self._served = False
            self._client_connected = False

    def drop_client(self, *, timeout_s: float = 2.0) -> bool:
        """Close the served client's connection; True if one was connected."""
        return bool(self._request("D", b"", "d", timeout_s)[0])

    @property
    def client_connected(self) -> bool:
        with self._lock:
            return self._client_connected

    def peek(self, address: int, length: int, *, timeout_s: float = 2.0) -> bytes:
        """``length`` bytes of the AVR's data space from ``address`` (RAM or I/O registers)."""
        if not 0 < length <= 255:
            raise ValueError(f"length must be 1..255, got {length}")
        payload = self._request("K", struct.pack("<HB", address, length), "k", timeout_s)
        return payload[2:]

    def peek_symbol(self, name: str, length: int) -> bytes:
        """The bytes of a firmware variable, by its symbol name."""
        return self.peek(symbol_address(self.elf, name), length)

    def profile(self, *, timeout_s: float = 2.0) -> FirmwareProfile:
        """Main-loop statistics (the board must have been started with ``profile=True``)."""
        payload = self._request("G", b"", "g", timeout_s)
        return FirmwareProfile(*_PROFILE.unpack(payload))

    def close(self) -> None:
        """Stop the bridge (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._send("Q")
        try:
            self._proc.wait(timeout=2.0)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait(timeout=2.0)
        with contextlib.suppress(OSError):
            self._sock.close()
        if self._proc.stderr is not None:
            self._proc.stderr.close()
        self._reader.join(timeout=2.0)

    def __enter__(self) -> FirmwareBoard:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:  # a forgotten board must not leave its bridge running
        with contextlib.suppress(Exception):
            if not self._closed and self._proc.poll() is None:
                self._proc.kill()



class FirmwareServer(TcpEndpoint):
    """The TCP port of a :class:`FirmwareBoard`, served by its bridge directly.

    The same interface as :class:`~convoy_runtime.tools.sim.virtual_arduino.VirtualArduinoServer`
    (a :class:`~convoy_runtime.tools.sim.net.TcpEndpoint` with ``drop_client`` and
    ``poll_input``), but the bytes
    do not pass through Python: the bridge, which runs the AVR in real time, accepts the
    client, resets the MCU on each new connection (DTR) and moves the UART's bytes itself. On
    a loaded machine a relay through the world's process would delay the host's commands on
    their way to a board whose clock does not wait, and trip its motor watchdog.

    Args:
        board: the board whose bridge serves the port.
        host: an IPv4 address to bind.
        port: TCP port, 0 for a free one; kept across ``close``/``start`` (a replug).
    """

    what = "firmware board"

    def __init__(self, board: FirmwareBoard, *, host: str = "127.0.0.1", port: int = 0) -> None:
        super().__init__(host=host, port=port)
        self._board = board
        self._listening = False

    @property
    def connections(self) -> int:
        """Clients accepted since the board started."""
        return self._board.connections

    @property
    def client_connected(self) -> bool:
        return self._board.client_connected

    def start(self) -> None:
        """Bind and listen (idempotent while running).

        Raises:
            DeviceError: the port cannot be bound.
        """
        if self._listening:
            return
        self._port = self._board.listen(self._host, self._port)
        self._listening = True

    def close(self) -> None:
        """Close the port and its client (idempotent)."""
        if not self._listening:
            return
        self._listening = False
        if self._board.alive:
            self._board.unlisten()

    def drop_client(self, *, timeout_s: float = 2.0) -> bool:
        """Close the current client's connection, as if the USB cable were pulled."""
        return self._listening and self._board.drop_client(timeout_s=timeout_s)

    def poll_input(self) -> None:
        """Nothing to do: the bridge reads its client as the bytes arrive."""
