"""A virtual Arduino speaking the exact link protocol of ``robots/firmware``, for the simulator.

:class:`VirtualArduino` is a pure state machine — bytes and times in, bytes out, no sockets —
that behaves like the firmware as seen from the serial port: HELLO on every (re)boot, SET_PARAMS,
ARM, ESTOP, SET_WHEELS with its ttl, the motor watchdog (≤ 300 ms, latched until ARM),
TELEMETRY at 50 Hz with cumulative encoder counts, ACK/NACK. The world simulator owns the
physics: it writes the wheels' cumulative encoder counts with :meth:`VirtualArduino.
set_encoder_counts` and reads :attr:`VirtualArduino.wheel_setpoints_radps` each physics step.

:class:`VirtualArduinoServer` serves one virtual Arduino on a TCP port so that the robot agent
opens ``socket://127.0.0.1:PORT`` exactly as it opens ``/dev/ttyACM0``. A new connection resets
the board, like the DTR line of a real Uno.

Threading: every public method of :class:`VirtualArduino` takes its internal lock, so the
world thread (``step``, ``set_encoder_counts``, ``wheel_setpoints_radps``) and the server thread
(``receive``, ``reset``) may call it concurrently. While served, output bytes go to the
server's sink under the arduino's lock (so two threads cannot reorder them); the sink only
appends to a buffer under the server's own lock and wakes the server thread, which does the
socket I/O. Lock order is always arduino → server buffer, never the reverse.
"""

from __future__ import annotations

import contextlib
import selectors
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from convoy_runtime.tools.sim.board_host import BoardHostSide, BoardStats
from convoy_runtime.tools.sim.net import TcpServer
from protocols.arduino_link import (
    MAX_TTL_MS,
    PROTOCOL_VERSION,
    Ack,
    Arm,
    Estop,
    Frame,
    FrameDecoder,
    Hello,
    Nack,
    NackStatus,
    Ping,
    ResetCause,
    SetParams,
    SetWheels,
    Telemetry,
    TelemetryFlags,
    encode_frame,
)

__all__ = [
    "FIRMWARE_VERSION",
    "ServedBoard",
    "VirtualArduino",
    "VirtualArduinoServer",
    "VirtualArduinoStats",
]

FIRMWARE_VERSION = (0, 1, 0)
"""Version the virtual board reports in HELLO (the real firmware's version, see its README)."""

_MAX_PWM = 255
_INT32_MOD = 1 << 32


def _wrap_int32(value: int) -> int:
    value %= _INT32_MOD
    return value - _INT32_MOD if value >= 1 << 31 else value


@dataclass
class VirtualArduinoStats(BoardStats):
    """Counters of a virtual Arduino since construction (not cleared by a reset)."""

    frames_received: int = 0
    estops: int = 0
    bytes_discarded_while_booting: int = 0


class VirtualArduino(BoardHostSide[VirtualArduinoStats]):
    """Byte-level model of the convoy firmware on an Arduino Uno.

    Args:
        ticks_per_rev: encoder counts per wheel revolution the board starts with (SET_PARAMS
            may change it; it only affects the PWM estimate here, the counts come from the world).
        telemetry_hz: TELEMETRY rate.
        watchdog_ms: motor watchdog period the board boots with (clamped to 1..300 ms).
        boot_delay_s: time from a reset to HELLO, during which received bytes are lost (a real
            Uno spends it in the bootloader); 0 sends HELLO at the first ``step`` after a reset.
    """

    def __init__(
        self,
        *,
        ticks_per_rev: int,
        telemetry_hz: float = 50.0,
        watchdog_ms: int = 300,
        boot_delay_s: float = 0.0,
    ) -> None:
        if ticks_per_rev <= 0:
            raise ValueError(f"ticks_per_rev must be positive, got {ticks_per_rev}")
        if telemetry_hz <= 0:
            raise ValueError(f"telemetry_hz must be positive, got {telemetry_hz}")
        self._lock = threading.RLock()
        self._default_ticks_per_rev = ticks_per_rev
        self._default_watchdog_ms = max(1, min(watchdog_ms, MAX_TTL_MS))
        self._telemetry_period_s = 1.0 / telemetry_hz
        self._boot_delay_s = boot_delay_s
        self._decoder = FrameDecoder()
        self._out = bytearray()
        self._sink: Callable[[bytes], None] | None = None
        self._now_s: float | None = None
        self._world_counts = (0, 0)
        self._stats = VirtualArduinoStats()
        self._power_up(ResetCause.POWER_ON)

    # -- state ------------------------------------------------------------------------------

    def _power_up(self, cause: ResetCause) -> None:
        """Everything a real reset clears: RAM state, parameters, counters, the UART buffers."""
        self._reset_flags = cause
        self._booted = False
        self._reset_at_s = self._now_s
        self._boot_time_s = 0.0
        self._seq = 0
        self._armed = False
        self._estop = False
        self._tripped = False
        self._setpoints_mradps = (0, 0)
        self._deadline_s = 0.0
        self._next_telemetry_s = 0.0
        self._ticks_per_rev = self._default_ticks_per_rev
        self._watchdog_ms = self._default_watchdog_ms
        self._kff_q8 = 0
        self._count_offset = self._world_counts
        self._out.clear()
        self._decoder.reset()

    def _send(self, frame: Frame) -> None:
        self._out += encode_frame(frame, self._seq)
        self._seq = (self._seq + 1) & 0xFF

    def _advance(self, now_s: float) -> None:
        """Move the board's time to ``now_s`` (never backwards): boot, then the watchdog."""
        if self._now_s is None or now_s > self._now_s:
            self._now_s = now_s
        now = self._now_s
        if not self._booted:
            if self._reset_at_s is None:
                self._reset_at_s = now
            if now - self._reset_at_s < self._boot_delay_s:
                return
            self._booted = True
            self._boot_time_s = now
            self._next_telemetry_s = now + self._telemetry_period_s
            self._stats.boots += 1
            major, minor, patch = FIRMWARE_VERSION
            # As the firmware: a delimiter first ends any fragment a reset left on the line.
            self._out += b"\x00"
            self._send(Hello(PROTOCOL_VERSION, major, minor, patch, int(self._reset_flags)))
        if self._armed and now >= self._deadline_s:
            self._armed = False
            self._tripped = True
            self._setpoints_mradps = (0, 0)
            self._stats.watchdog_trips += 1

    def _pwm(self, setpoint_mradps: int) -> int:
        # The world models the motor; this is the feed-forward part of the firmware's PID, so
        # telemetry shows a plausible drive level and saturation.
        raw = round(self._kff_q8 * setpoint_mradps / 256_000)
        return max(-_MAX_PWM, min(_MAX_PWM, raw))

    def _host_flags(self) -> TelemetryFlags:
        flags = TelemetryFlags(0)
        if self._armed:
            flags |= TelemetryFlags.ARMED
        if self._tripped:
            flags |= TelemetryFlags.WATCHDOG_TRIPPED
        if self._estop:
            flags |= TelemetryFlags.ESTOP_LATCHED
        return flags

    def _telemetry(self) -> Telemetry:
        left_pwm, right_pwm = (self._pwm(s) for s in self._setpoints_mradps)
        flags = self._host_flags()
        if _MAX_PWM in (abs(left_pwm), abs(right_pwm)):
            flags |= TelemetryFlags.SATURATED
        if self._reset_flags & ResetCause.WATCHDOG:
            flags |= TelemetryFlags.HW_WATCHDOG_RESET
        assert self._now_s is not None
        # The epsilon keeps float noise from flooring 0.1 s to 99 ms.
        millis = int((self._now_s - self._boot_time_s) * 1000.0 + 1e-6) & 0xFFFFFFFF
        left = _wrap_int32(self._world_counts[0] - self._count_offset[0])
        right = _wrap_int32(self._world_counts[1] - self._count_offset[1])
        return Telemetry(millis, left, right, left_pwm, right_pwm, int(flags))

    def _handle(self, seq: int, frame: Frame) -> None:
        status = NackStatus.OK
        now = self._now_s if self._now_s is not None else 0.0
        if isinstance(frame, SetWheels):
            if self._estop:
                status = NackStatus.ESTOP_LATCHED
            elif not self._armed:
                status = NackStatus.NOT_ARMED
            else:
                ttl_ms = frame.ttl_ms if frame.ttl_ms > 0 else self._watchdog_ms
                self._setpoints_mradps = (frame.left_mradps, frame.right_mradps)
                self._deadline_s = now + min(ttl_ms, self._watchdog_ms) / 1000.0
        elif isinstance(frame, SetParams):
            if frame.ticks_per_rev == 0 or frame.watchdog_ms == 0:
                status = NackStatus.BAD_VALUE
            else:
                self._ticks_per_rev = frame.ticks_per_rev
                self._kff_q8 = frame.kff_q8
                self._watchdog_ms = min(frame.watchdog_ms, MAX_TTL_MS)
        elif isinstance(frame, Arm):
            self._armed = True
            self._estop = False
            self._tripped = False
            self._setpoints_mradps = (0, 0)
            self._deadline_s = now + self._watchdog_ms / 1000.0
        elif isinstance(frame, Estop):
            self._estop = True
            self._armed = False
            self._setpoints_mradps = (0, 0)
            self._stats.estops += 1
        elif not isinstance(frame, Ping):
            # Board→host frame types make no sense from the host: refuse like the firmware.
            status = NackStatus.UNKNOWN_TYPE
        if status is NackStatus.OK:
            self._send(Ack(seq, 0))
            self._stats.acks_sent += 1
        else:
            self._send(Nack(seq, int(status)))
            self._stats.nacks_sent += 1

    # -- public interface -------------------------------------------------------------------

    def receive(self, data: bytes, now_s: float) -> None:
        """Bytes from the host arriving at ``now_s`` (seconds, the same clock as ``step``)."""
        with self._lock:
            self._advance(now_s)
            if not self._booted:
                self._stats.bytes_discarded_while_booting += len(data)
                return
            for received in self._decoder.feed(data):
                self._stats.frames_received += 1
                self._handle(received.seq, received.frame)
            self._stats.rejected = dict(self._decoder.rejected)
            self._flush_to_sink()

    def step(self, now_s: float) -> bytes:
        """Advance the board to ``now_s`` (seconds): boot banner, watchdog, telemetry.

        Returns:
            The bytes for the host that no output sink took: everything produced since the
            last call when the board is not served, nothing while a
            :class:`VirtualArduinoServer` delivers them itself.
        """
        with self._lock:
            self._advance(now_s)
            now = self._now_s
            assert now is not None
            if self._booted and now >= self._next_telemetry_s:
                self._send(self._telemetry())
                self._stats.telemetry_sent += 1
                # A late step sends one frame and re-phases instead of bursting to catch up.
                behind = now - self._next_telemetry_s
                self._next_telemetry_s = (
                    now + self._telemetry_period_s
                    if behind > self._telemetry_period_s
                    else self._next_telemetry_s + self._telemetry_period_s
                )
            self._flush_to_sink()
            out = bytes(self._out)
            self._out.clear()
            return out

    @property
    def wheel_setpoints_radps(self) -> tuple[float, float]:
        """(left, right) wheel speed the motors are commanded to, rad/s; (0, 0) when stopped."""
        with self._lock:
            if not self._armed:
                return (0.0, 0.0)
            left, right = self._setpoints_mradps
            return (left / 1000.0, right / 1000.0)

    def set_encoder_counts(self, left: int, right: int) -> None:
        """The world's cumulative encoder counts of the left and right wheel (forward positive).

        The board reports them relative to its last reset, like the real counters in RAM.
        """
        with self._lock:
            self._world_counts = (int(left), int(right))

    def reset(self, cause: str = "external") -> None:
        """Simulate a board reset: ``"power_on"``, ``"external"``, ``"brown_out"``, ``"watchdog"``.

        The board forgets its parameters, disarms, restarts its counters at 0 and sends a new
        HELLO after ``boot_delay_s``.
        """
        try:
            flag = ResetCause[cause.upper()]
        except KeyError:
            raise ValueError(f"unknown reset cause {cause!r}") from None
        with self._lock:
            self._power_up(flag)

    @property
    def ticks_per_rev(self) -> int:
        """Encoder counts per wheel revolution currently configured."""
        with self._lock:
            return self._ticks_per_rev

    @property
    def watchdog_ms(self) -> int:
        """Motor watchdog period currently configured, ms."""
        with self._lock:
            return self._watchdog_ms


class ServedBoard(Protocol):
    """What :class:`VirtualArduinoServer` needs of a board: a :class:`VirtualArduino`, or the
    firmware in simavr (:class:`convoy_runtime.tools.sim.firmware_board.FirmwareBoard`)."""

    def receive(self, data: bytes, now_s: float) -> None: ...
    def step(self, now_s: float) -> bytes: ...
    def reset(self, cause: str = "external") -> None: ...
    def set_output_sink(self, sink: Callable[[bytes], None] | None) -> None: ...
    @property
    def now_s(self) -> float | None: ...


class VirtualArduinoServer(TcpServer):
    """Serve one :class:`VirtualArduino` (or another :class:`ServedBoard`) on TCP, one client
    at a time.

    A new connection replaces the previous client and resets the board (the DTR reset of a
    real Uno), so the client sees a fresh HELLO. Bytes the board produces while no client is
    connected are lost, like a UART with nothing attached.

    Args:
        arduino: the board to serve.
        host: address to bind; loopback by default.
        port: TCP port, 0 for a free one (see :attr:`port`); kept across ``close``/``start``
            so that a replugged device comes back at the same address.
        self_step_hz: if set, the server thread also advances the board on
            ``time.monotonic()`` at this rate — for tools and tests that run no world. Leave
            unset when a world steps the board.
        max_pending_bytes: output buffered for a client that does not read; older bytes are
            dropped beyond it (a UART never waits for its reader).
    """

    def __init__(
        self,
        arduino: ServedBoard,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        self_step_hz: float | None = None,
        max_pending_bytes: int = 65536,
    ) -> None:
        super().__init__(host=host, port=port)
        self._arduino = arduino
        self._step_period_s = 1.0 / self_step_hz if self_step_hz else None
        self._max_pending_bytes = max_pending_bytes
        self._out_lock = threading.Lock()
        self._read_lock = threading.Lock()
        self._pending = bytearray()
        self._client: socket.socket | None = None
        self._drop_request = threading.Event()
        self._dropped = threading.Event()
        self.connections = 0
        """Clients accepted since construction."""

    @property
    def client_connected(self) -> bool:
        """A client is currently connected."""
        with self._out_lock:
            return self._client is not None

    what = "virtual Arduino"

    def _on_start(self) -> None:
        self._arduino.set_output_sink(self._deliver)

    def _on_close(self) -> None:
        self._arduino.set_output_sink(None)
        with self._out_lock:
            client, self._client = self._client, None
            self._pending.clear()
        if client is not None:
            client.close()

    def drop_client(self, *, timeout_s: float = 2.0) -> bool:
        """Close the current client's connection, as if the USB cable were pulled.

        Returns:
            True if a client was connected and has been dropped within ``timeout_s``.
        """
        if self._thread is None or not self.client_connected:
            return False
        self._dropped.clear()
        self._drop_request.set()
        self.wake()
        return self._dropped.wait(timeout_s)

    # -- server thread ----------------------------------------------------------------------

    def _deliver(self, data: bytes) -> None:
        """Output sink of the arduino: called with the arduino's lock held, must not block."""
        with self._out_lock:
            if self._client is None:
                return
            self._pending += data
            excess = len(self._pending) - self._max_pending_bytes
            if excess > 0:
                del self._pending[:excess]
        self.wake()

    def _now_s(self) -> float:
        now = self._arduino.now_s
        return now if now is not None else time.monotonic()

    def _accept(self) -> None:
        client = self._accept_client()
        if client is None:
            return
        client.setblocking(False)
        self._close_client()
        with self._out_lock:
            self._client = client
            self._pending.clear()
        self.connections += 1
        self._arduino.reset("external")

    def _close_client(self) -> None:
        with self._out_lock:
            client, self._client = self._client, None
            self._pending.clear()
        if client is not None:
            client.close()

    def _send_pending(self) -> None:
        with self._out_lock:
            client = self._client
            if client is None or not self._pending:
                return
            try:
                sent = client.send(self._pending)
            except BlockingIOError:
                return
            except OSError:
                sent = -1
            if sent > 0:
                del self._pending[:sent]
        if sent < 0:
            self._close_client()

    def _serve(self, selector: selectors.BaseSelector) -> None:
        registered: socket.socket | None = None
        next_step_s = time.monotonic()
        while not self._stop.is_set():
            if self._drop_request.is_set():
                self._drop_request.clear()
                self._close_client()
                self._dropped.set()
            with self._out_lock:
                client = self._client
                want_write = bool(self._pending)
            if client is not registered:
                if registered is not None:
                    with contextlib.suppress(KeyError, ValueError):
                        selector.unregister(registered)
                if client is not None:
                    selector.register(client, selectors.EVENT_READ, "client")
                registered = client
            if client is not None:
                events = selectors.EVENT_READ | (selectors.EVENT_WRITE if want_write else 0)
                selector.modify(client, events, "client")
            timeout_s = 0.05
            if self._step_period_s is not None:
                timeout_s = max(0.0, min(timeout_s, next_step_s - time.monotonic()))
            for key, mask in selector.select(timeout_s):
                if key.data == "accept":
                    self._accept()
                elif key.data == "wake":
                    self._drain_wake()
                elif mask & selectors.EVENT_READ:
                    self._read_client(key.fileobj)  # type: ignore[arg-type]
            if self._step_period_s is not None and time.monotonic() >= next_step_s:
                self._arduino.step(time.monotonic())
                next_step_s += self._step_period_s
                next_step_s = max(next_step_s, time.monotonic() - self._step_period_s)
            self._send_pending()

    def poll_input(self) -> None:
        """Hand the board every byte already waiting from the client, at the board's current
        time. The world calls this before it advances the board's clock: a real UART's
        interrupt takes each byte as it arrives, so a command that reached the socket in time
        must not trip the motor watchdog just because this server's thread had not run yet
        (the simulator process is busy). A closed connection is left to the server thread."""
        with self._out_lock:
            client = self._client
        if client is None:
            return
        with self._read_lock:
            while True:
                try:
                    data = client.recv(4096)
                except OSError:  # BlockingIOError: nothing waiting; others: the thread sees it
                    return
                if not data:
                    return
                self._arduino.receive(data, self._now_s())

    def _read_client(self, client: socket.socket) -> None:
        with self._read_lock:
            try:
                data = client.recv(4096)
            except BlockingIOError:
                return
            except OSError:
                data = b""
            if data:
                # Under the lock: the physics thread's poll_input reads the same socket, and
                # the board must see the bytes in the order they came.
                self._arduino.receive(data, self._now_s())
                return
        with self._out_lock:
            is_current = client is self._client
        if is_current:
            self._close_client()
