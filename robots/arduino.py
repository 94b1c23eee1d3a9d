"""Host driver of the robot's Arduino over the serial link (``docs/arduino-link.md``).

Numpy-free; runs on the robot's Raspberry Pi. The port is any pyserial URL: ``/dev/ttyACM0`` on
a robot, ``socket://127.0.0.1:PORT`` against the simulator's virtual Arduino, ``loop://`` in
tests. Opening the port of an Uno resets it (DTR), so :meth:`ArduinoLink.open` waits for the
board's HELLO, then sends SET_PARAMS and ARM.

A reader thread decodes the board's frames, resynchronises after garbage, re-sends the
parameters and re-arms after a board reset (a new HELLO, or the board's clock going
backwards), reopens the port with capped backoff after the device disappears, and integrates
the cumulative encoder counts into wheel odometry. Counts are always differenced between two
telemetry frames of the same boot, so a reset never makes the pose jump; and after a reset
while the link was up, the first frame of the new boot is counted from zero, where the board's
counters started, so what the wheels rolled since the reset is not lost either. (What they
rolled between the last frame before the reset and the reset itself was never counted: at most
one frame period, or the 128 ms of a hang the hardware watchdog ends.)

Size: Long because :class:`ArduinoLink` is one life cycle on one serial port: the handshake,
the reader thread, the re-arming after a board reset, the reconnection and the odometry share
the link's state (under its state lock).
"""

from __future__ import annotations

import contextlib
import enum
import logging
import math
import os
import select
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from types import TracebackType
from typing import Any

import serial

from convoy_runtime.engine.errors import DeviceError
from protocols.arduino_link import (
    MAX_TTL_MS,
    Ack,
    Arm,
    Estop,
    Frame,
    FrameDecoder,
    FrameType,
    Hello,
    Nack,
    NackStatus,
    Ping,
    SetParams,
    Telemetry,
    encode_frame,
    encode_set_wheels,
)
from protocols.geometry import wrap_angle
from robots.serial_port import raw_descriptor

__all__ = [
    "ArduinoLink",
    "LinkState",
    "LinkStats",
    "LinkStatus",
    "PidGains",
    "WheelOdometry",
]

_log = logging.getLogger(__name__)

FrameSentCallback = Callable[[FrameType, int, int], None]
"""``on_frame_sent(frame_type, seq, t_ns)``: called right after a frame was written to the port,
``t_ns`` from ``time.monotonic_ns()``."""

_INT16_MAX = 0x7FFF
_INT32_MOD = 1 << 32
_U32_MOD = 1 << 32
_BOOT = Telemetry(millis_ms=0, left_count=0, right_count=0, left_pwm=0, right_pwm=0, flags=0)
"""A board's counters and clock at boot: what the first frame after a reset counts from."""


def _wrap_int32(value: int) -> int:
    value %= _INT32_MOD
    return value - _INT32_MOD if value >= 1 << 31 else value




class LinkState(enum.Enum):
    """Where the link is: closed, waiting for HELLO, up, or lost and reopening."""

    CLOSED = "closed"
    CONNECTING = "connecting"
    CONNECTED = "connected"
    RECONNECTING = "reconnecting"


@dataclass(frozen=True)
class PidGains:
    """Wheel-speed PID gains sent to the board, in PWM counts (0..255 full scale).

    Attributes:
        kp: per rad/s of speed error.
        ki: per rad of integrated speed error.
        kd: per rad/s² of error derivative.
        kff: feed-forward, per rad/s of setpoint.
    """

    kp: float = 20.0
    ki: float = 40.0
    kd: float = 0.0
    kff: float = 25.0

    def q8(self) -> tuple[int, int, int, int]:
        """The gains as unsigned Q8.8 (raw = round(value · 256), clamped to 0..65535)."""
        return tuple(  # type: ignore[return-value]
            max(0, min(0xFFFF, round(g * 256))) for g in (self.kp, self.ki, self.kd, self.kff)
        )


@dataclass(frozen=True)
class WheelOdometry:
    """Dead-reckoned pose from the encoders since the link was opened (odometry frame).

    Attributes:
        stamp_ns: host ``time.monotonic_ns()`` when the telemetry behind it arrived (0: none).
        board_millis_ms: the board's clock in that telemetry.
        x_m, y_m, yaw_rad: pose in the odometry frame (starts at 0, 0, 0).
        v_mps, omega_radps: body velocity averaged over the driver's velocity window.
        left_m, right_m: distance rolled by each wheel (signed, cumulative).
        left_radps, right_radps: wheel speeds over the same window.
    """

    stamp_ns: int = 0
    board_millis_ms: int = 0
    x_m: float = 0.0
    y_m: float = 0.0
    yaw_rad: float = 0.0
    v_mps: float = 0.0
    omega_radps: float = 0.0
    left_m: float = 0.0
    right_m: float = 0.0
    left_radps: float = 0.0
    right_radps: float = 0.0


@dataclass(frozen=True)
class LinkStatus:
    """A snapshot of the link and of the board's latched state.

    Attributes:
        state: the :class:`LinkState`.
        connected: HELLO received on the open port and parameters sent.
        armed, watchdog_tripped, estop_latched, saturated: flags of the latest telemetry.
        last_telemetry_age_s: seconds since the latest telemetry arrived (None: none yet).
        hello: the board's latest HELLO.
    """

    state: LinkState
    connected: bool
    armed: bool
    watchdog_tripped: bool
    estop_latched: bool
    saturated: bool
    last_telemetry_age_s: float | None
    hello: Hello | None


@dataclass(frozen=True)
class LinkStats:
    """Counters since the driver was constructed.

    Attributes:
        frames_ok: board frames decoded.
        rejected: frames discarded by reason (``crc``, ``cobs``, ``oversized``, ...).
        resyncs: times the decoder skipped to the next delimiter.
        frames_lost: gaps in the board's sequence numbers (frames lost on the line).
        frames_sent: frames written to the port.
        nacks: NACKs received by :class:`NackStatus` name.
        unexpected_frames: valid frames of a host→board type (e.g. an echo on ``loop://``).
        board_resets: HELLOs (or board clock jumps back) while the link was up.
        reconnects: times the port was reopened after being lost.
    """

    frames_ok: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    resyncs: int = 0
    frames_lost: int = 0
    frames_sent: int = 0
    nacks: dict[str, int] = field(default_factory=dict)
    unexpected_frames: int = 0
    board_resets: int = 0
    reconnects: int = 0


class _Waiter:
    """One command awaiting its ACK/NACK."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.reply: Ack | Nack | None = None


class ArduinoLink:
    """Driver of the convoy firmware's serial link.

    Args:
        url: pyserial URL of the port (``/dev/ttyACM0``, ``socket://127.0.0.1:7101``, ``loop://``).
        wheel_radius_m: wheel radius.
        wheel_base_m: distance between the two wheels' contact points.
        ticks_per_rev: encoder counts per wheel revolution as the firmware counts them.
        baudrate: serial speed (the firmware runs at 115200).
        gains: wheel-speed PID gains sent in SET_PARAMS.
        watchdog_ms: motor watchdog period sent in SET_PARAMS (the board caps it at 300).
        hello_timeout_s: how long to wait for HELLO after opening (an Uno's bootloader takes
            up to ~2 s after the DTR reset).
        ack_timeout_s: how long to wait for an ACK in :meth:`arm` and :meth:`ping`.
        reconnect_backoff_s, reconnect_backoff_max_s: first and largest delay between attempts
            to reopen a lost port (doubling in between).
        on_frame_sent: optional ``(frame_type, seq, t_ns)`` callback, called right after every
            frame has been written to the port (from the writing thread; keep it short).
    """

    def __init__(
        self,
        url: str,
        *,
        wheel_radius_m: float,
        wheel_base_m: float,
        ticks_per_rev: int,
        baudrate: int = 115200,
        gains: PidGains | None = None,
        watchdog_ms: int = MAX_TTL_MS,
        hello_timeout_s: float = 3.0,
        ack_timeout_s: float = 0.5,
        reconnect_backoff_s: float = 0.1,
        reconnect_backoff_max_s: float = 2.0,
        velocity_window_s: float = 0.1,
        on_frame_sent: FrameSentCallback | None = None,
    ) -> None:
        if wheel_radius_m <= 0 or wheel_base_m <= 0:
            raise ValueError("wheel_radius_m and wheel_base_m must be positive")
        if not 0 < ticks_per_rev <= 0xFFFF:
            raise ValueError(f"ticks_per_rev must be in 1..65535, got {ticks_per_rev}")
        if not 0 < watchdog_ms <= MAX_TTL_MS:
            raise ValueError(f"watchdog_ms must be in 1..{MAX_TTL_MS}, got {watchdog_ms}")
        self._url = url
        self._wheel_radius_m = wheel_radius_m
        self._wheel_base_m = wheel_base_m
        self._ticks_per_rev = ticks_per_rev
        self._m_per_tick = 2.0 * math.pi * wheel_radius_m / ticks_per_rev
        self._baudrate = baudrate
        self._gains = gains or PidGains()
        self._watchdog_ms = watchdog_ms
        self._hello_timeout_s = hello_timeout_s
        self._ack_timeout_s = ack_timeout_s
        self._backoff_s = reconnect_backoff_s
        self._backoff_max_s = reconnect_backoff_max_s
        self._on_frame_sent = on_frame_sent
        self._velocity_window_ms = velocity_window_s * 1000.0
        # (board time since the baseline in ms, left_m, right_m) of recent telemetry.
        self._velocity_window: deque[tuple[int, float, float]] = deque()

        # _write_lock: the port handle, the seq counter and the ACK waiters.
        # _state_lock: everything the reader thread publishes (telemetry, odometry, stats).
        self._write_lock = threading.Lock()
        self._state_lock = threading.Lock()
        self._port: Any = None
        self._seq = 0
        self._waiters: dict[int, _Waiter] = {}
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._ready = threading.Event()

        self._decoder = FrameDecoder()
        self._state = LinkState.CLOSED
        self._connected = False
        self._hello: Hello | None = None
        self._hello_deadline_s = 0.0
        self._arm_seq: int | None = None
        self._telemetry: Telemetry | None = None
        self._telemetry_mono_s: float | None = None
        self._prev_telemetry: Telemetry | None = None
        self._last_board_seq: int | None = None
        self._odometry: WheelOdometry | None = WheelOdometry()
        """The latest odometry as handed out; None: built from ``_odometry_state`` when read."""
        self._odometry_state = _odometry_fields(WheelOdometry())
        """The odometry's fields (WheelOdometry's order), updated on every telemetry frame; the
        frame rate is above the control rate, so the snapshot object is built only when read."""
        self._frames_lost = 0
        self._frames_sent = 0
        self._nacks: dict[str, int] = {}
        self._unexpected = 0
        self._board_resets = 0
        self._reconnects = 0
        self._count_from_boot = False
        """After a reset while the link was up: count the new boot's first frame from zero."""
        self._fd: int | None = None
        """The open port's descriptor (None: an in-memory port such as ``loop://``)."""

    # -- lifecycle --------------------------------------------------------------------------

    @property
    def url(self) -> str:
        """The pyserial URL of the port."""
        return self._url

    def open(self) -> None:
        """Open the port, wait for HELLO, send SET_PARAMS and ARM, start the reader thread.

        Raises:
            DeviceError: the port cannot be opened, or no HELLO (or no ACK of ARM) arrived
                within ``hello_timeout_s`` + ``ack_timeout_s``; the message names the port.
        """
        if self._thread is not None:
            return
        port = self._open_port()
        self._stop.clear()
        self._ready.clear()
        with self._write_lock:
            self._port = port
        self._on_port_opened()
        self._thread = threading.Thread(target=self._run, name="arduino-link", daemon=True)
        self._thread.start()
        if not self._ready.wait(self._hello_timeout_s + self._ack_timeout_s):
            with self._state_lock:
                hello = self._hello
            self.close()
            if hello is None:
                raise DeviceError(
                    f"no HELLO from the Arduino on {self._url} within {self._hello_timeout_s} s "
                    "(wrong port or baud rate, firmware not flashed, or board not resetting?)"
                )
            raise DeviceError(f"the Arduino on {self._url} sent HELLO but did not ACK ARM")

    def close(self) -> None:
        """Command both wheels to zero (best effort), stop the reader thread, close the port."""
        thread = self._thread
        if thread is None:
            return
        with contextlib.suppress(DeviceError):
            self.stop()
        self._stop.set()
        thread.join(timeout=5.0)
        self._thread = None
        self._drop_port(LinkState.CLOSED)

    def __enter__(self) -> ArduinoLink:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # -- commands ---------------------------------------------------------------------------

    def set_wheels(self, left_radps: float, right_radps: float, *, ttl_ms: int = MAX_TTL_MS) -> int:
        """Command wheel angular speeds (rad/s, forward positive), valid for ``ttl_ms``.

        ``ttl_ms`` is clamped to 0..300 (0: the board's watchdog period); speeds are sent in
        mrad/s, saturated to ±32.767 rad/s.

        Returns:
            The frame's sequence number.

        Raises:
            DeviceError: the port is not connected or the write failed.
            ValueError: a speed is not finite.
        """
        if not (math.isfinite(left_radps) and math.isfinite(right_radps)):
            raise ValueError(f"wheel speeds must be finite, got {left_radps}, {right_radps}")
        ttl = max(0, min(MAX_TTL_MS, int(ttl_ms)))

        left = max(-_INT16_MAX, min(_INT16_MAX, round(left_radps * 1000.0)))
        right = max(-_INT16_MAX, min(_INT16_MAX, round(right_radps * 1000.0)))
        return self._write(FrameType.SET_WHEELS,
                           lambda seq: encode_set_wheels(left, right, ttl, seq))

    def set_velocity(self, v_mps: float, omega_radps: float, *, ttl_ms: int = MAX_TTL_MS) -> int:
        """Command a body velocity (m/s forward, rad/s counter-clockwise) via wheel speeds.

        Returns:
            The SET_WHEELS frame's sequence number.
        """
        half_base_m = self._wheel_base_m / 2.0
        left_radps = (v_mps - omega_radps * half_base_m) / self._wheel_radius_m
        right_radps = (v_mps + omega_radps * half_base_m) / self._wheel_radius_m
        return self.set_wheels(left_radps, right_radps, ttl_ms=ttl_ms)

    def stop(self) -> int:
        """Command both wheels to zero speed (the board stays armed)."""
        return self.set_wheels(0.0, 0.0)

    def estop(self) -> int:
        """Send ESTOP: the board stops both motors and stays stopped until :meth:`arm`.

        Does not wait for the ACK, so it is safe on a shutdown path.
        """
        return self._write_frame(Estop())

    def arm(self) -> None:
        """Send ARM (clears the watchdog and ESTOP latches) and wait for its ACK.

        Raises:
            DeviceError: not connected, NACKed, or no ACK within ``ack_timeout_s``.
        """
        self._request(Arm())

    def request_arm(self) -> int:
        """Send ARM without waiting for its ACK (safe on the control loop's thread); the next
        telemetry shows whether the board took it. Returns the frame's sequence number.

        Raises:
            DeviceError: not connected, or the write failed.
        """
        return self._write_frame(Arm())

    def ping(self) -> float:
        """Send PING and wait for its ACK; returns the round trip in seconds.

        Raises:
            DeviceError: not connected or no ACK within ``ack_timeout_s``.
        """
        start_s = time.monotonic()
        self._request(Ping())
        return time.monotonic() - start_s

    # -- observations -----------------------------------------------------------------------

    @property
    def telemetry(self) -> Telemetry | None:
        """The latest TELEMETRY frame (None before the first)."""
        with self._state_lock:
            return self._telemetry

    @property
    def odometry(self) -> WheelOdometry:
        """A snapshot of the wheel odometry."""
        with self._state_lock:
            odo = self._odometry
            if odo is None:
                odo = self._odometry = WheelOdometry(*self._odometry_state)
            return odo

    @property
    def board_resets(self) -> int:
        """``stats.board_resets`` without the rest of the snapshot (read every control tick)."""
        with self._state_lock:
            return self._board_resets

    @property
    def status(self) -> LinkStatus:
        """A snapshot of the link state and the board's latched flags."""
        with self._state_lock:
            tel = self._telemetry
            age_s = (
                None
                if self._telemetry_mono_s is None
                else time.monotonic() - self._telemetry_mono_s
            )
            return LinkStatus(
                state=self._state,
                connected=self._connected,
                armed=bool(tel and tel.armed),
                watchdog_tripped=bool(tel and tel.watchdog_tripped),
                estop_latched=bool(tel and tel.estop_latched),
                saturated=bool(tel and tel.saturated),
                last_telemetry_age_s=age_s,
                hello=self._hello,
            )

    @property
    def stats(self) -> LinkStats:
        """A snapshot of the link's counters."""
        with self._state_lock:
            return LinkStats(
                frames_ok=self._decoder.frames_ok,
                rejected=dict(self._decoder.rejected),
                resyncs=self._decoder.resyncs,
                frames_lost=self._frames_lost,
                frames_sent=self._frames_sent,
                nacks=dict(self._nacks),
                unexpected_frames=self._unexpected,
                board_resets=self._board_resets,
                reconnects=self._reconnects,
            )

    # -- writing ----------------------------------------------------------------------------

    def _open_port(self) -> Any:
        try:
            # timeout=0: reads never block; the reader thread waits on the descriptor itself.
            return serial.serial_for_url(
                self._url, baudrate=self._baudrate, timeout=0, write_timeout=1.0
            )
        except (serial.SerialException, OSError, ValueError) as error:
            raise DeviceError(f"cannot open the Arduino port {self._url}: {error}") from error

    def _write_frame(self, frame: Frame, waiter: _Waiter | None = None) -> int:
        return self._write(frame.TYPE, lambda seq: encode_frame(frame, seq), waiter)

    def _write(self, frame_type: FrameType, wire: Callable[[int], bytes],
               waiter: _Waiter | None = None) -> int:
        """Write the frame ``wire(seq)`` gives for the next sequence number; returns it."""
        with self._write_lock:
            port = self._port
            if port is None:
                raise DeviceError(f"the Arduino on {self._url} is not connected")
            seq = self._seq
            self._seq = (seq + 1) & 0xFF
            if waiter is not None:
                self._waiters[seq] = waiter
            try:
                data = wire(seq)
                # Straight to the descriptor when it takes the whole frame at once (it has
                # room: a frame is a few bytes); anything else goes through pyserial, which
                # waits for room up to the write timeout.
                fd = self._fd
                written = 0
                if fd is not None:
                    with contextlib.suppress(BlockingIOError, InterruptedError):
                        written = os.write(fd, data)
                if written < len(data):
                    port.write(data[written:])
            except (serial.SerialException, OSError) as error:
                self._waiters.pop(seq, None)
                raise DeviceError(f"write to the Arduino on {self._url} failed: {error}") from error
            sent_ns = time.monotonic_ns()
        with self._state_lock:
            self._frames_sent += 1
        if self._on_frame_sent is not None:
            try:
                self._on_frame_sent(frame_type, seq, sent_ns)
            except Exception:
                # A faulty observer must not break the command path or the reader thread.
                _log.exception("on_frame_sent callback failed")
        return seq

    def _request(self, frame: Frame) -> Ack:
        waiter = _Waiter()
        seq = self._write_frame(frame, waiter)
        try:
            if not waiter.event.wait(self._ack_timeout_s):
                raise DeviceError(
                    f"no ACK of {frame.TYPE.name} from the Arduino on {self._url} "
                    f"within {self._ack_timeout_s} s"
                )
        finally:
            with self._write_lock:
                self._waiters.pop(seq, None)
        reply = waiter.reply
        if isinstance(reply, Nack):
            raise DeviceError(
                f"the Arduino on {self._url} refused {frame.TYPE.name}: "
                f"{_status_name(reply.status)}"
            )
        if reply is None:
            raise DeviceError(f"the Arduino on {self._url} went away before answering")
        return reply

    # -- reader thread ----------------------------------------------------------------------

    def _on_port_opened(self) -> None:
        self._decoder.reset()
        with self._write_lock:
            self._fd = raw_descriptor(self._port)
        with self._state_lock:
            self._state = LinkState.CONNECTING
            self._connected = False
            self._prev_telemetry = None
            self._count_from_boot = False
            self._last_board_seq = None
            self._hello_deadline_s = time.monotonic() + self._hello_timeout_s
            self._arm_seq = None
            # Until this boot's HELLO, the board's flags are unknown.
            self._telemetry = None

    def _drop_port(self, state: LinkState) -> None:
        with self._write_lock:
            port, self._port = self._port, None
            self._fd = None
            waiters = list(self._waiters.values())
            self._waiters.clear()
        for waiter in waiters:
            waiter.event.set()
        if port is not None:
            with contextlib.suppress(serial.SerialException, OSError):
                port.close()
        with self._state_lock:
            self._state = state
            self._connected = False
            self._prev_telemetry = None

    def _read(self, port: Any, fd: int | None, timeout_s: float) -> bytes:
        """What the port has, waiting up to ``timeout_s`` for the first byte (b"": nothing).

        With a descriptor (a tty, a socket) the thread blocks in ``select`` and takes all that
        is there with one ``os.read``: no per-read objects of pyserial's. Readable with nothing
        to read is a vanished device (or a closed socket).
        """
        if fd is None:
            # loop:// and other in-memory ports have no descriptor: poll briefly.
            if not port.in_waiting:
                self._stop.wait(min(timeout_s, 0.005))
            return bytes(port.read(4096))
        if not select.select((fd,), (), (), timeout_s)[0]:
            return b""
        try:
            data = os.read(fd, 4096)
        except (BlockingIOError, InterruptedError):
            return b""
        if not data:
            raise serial.SerialException("the port reports data but returned none (device "
                                         "disconnected or the connection closed?)")
        return data

    def _run(self) -> None:
        backoff_s = self._backoff_s
        while not self._stop.is_set():
            with self._write_lock:
                port = self._port
            if port is None:
                if self._stop.wait(backoff_s):
                    break
                try:
                    port = self._open_port()
                except DeviceError as error:
                    _log.debug("reopen failed: %s", error)
                    backoff_s = min(backoff_s * 2.0, self._backoff_max_s)
                    continue
                with self._write_lock:
                    self._port = port
                self._on_port_opened()
                with self._state_lock:
                    self._reconnects += 1
                continue
            try:
                data = self._read(port, self._fd, 0.05)
            except (serial.SerialException, OSError, ValueError, TypeError) as error:
                # pyserial raises these when the device vanishes or the socket closes.
                _log.warning("Arduino on %s lost: %s", self._url, error)
                self._drop_port(LinkState.RECONNECTING)
                continue
            if data:
                self._process(data)
                if self._connected:
                    backoff_s = self._backoff_s
            elif self._state is LinkState.CONNECTING and time.monotonic() > self._hello_deadline_s:
                # Reopening resets an Uno; a silent port is retried like a lost one.
                if self._ready.is_set() or self._stop.is_set():
                    self._drop_port(LinkState.RECONNECTING)
                else:
                    # open() is still waiting and will report the missing HELLO itself.
                    self._stop.wait(0.01)

    def _process(self, data: bytes) -> None:
        for received in self._decoder.feed(data):
            frame = received.frame
            if type(frame) is Telemetry:
                # 50 a second: the sequence check under the telemetry's own lock.
                self._on_telemetry(frame, received.seq)
                continue
            with self._state_lock:
                if self._last_board_seq is not None and not isinstance(frame, Hello):
                    self._frames_lost += (received.seq - self._last_board_seq - 1) & 0xFF
                self._last_board_seq = received.seq
            if isinstance(frame, Telemetry):
                self._on_telemetry(frame, None)
            elif isinstance(frame, Hello):
                self._on_hello(frame)
            elif isinstance(frame, Ack | Nack):
                self._on_reply(frame)
            else:
                with self._state_lock:
                    self._unexpected += 1

    def _on_hello(self, hello: Hello) -> None:
        with self._state_lock:
            if self._state is LinkState.CONNECTED:
                self._board_resets += 1
                _log.warning("Arduino on %s reset (%s)", self._url, hello.reset_causes)
                self._count_from_boot = True
            self._hello = hello
            self._prev_telemetry = None
        self._configure()

    def _configure(self) -> None:
        """Send SET_PARAMS then ARM after a boot; the ARM's ACK marks the link connected."""
        kp, ki, kd, kff = self._gains.q8()
        try:
            self._write_frame(SetParams(self._ticks_per_rev, kp, ki, kd, kff, self._watchdog_ms))
            arm_seq = self._write_frame(Arm())
        except DeviceError as error:
            _log.warning("configuring the Arduino on %s failed: %s", self._url, error)
            return
        with self._state_lock:
            self._arm_seq = arm_seq
            self._state = LinkState.CONNECTED
            self._connected = True

    def _on_reply(self, reply: Ack | Nack) -> None:
        with self._write_lock:
            waiter = self._waiters.get(reply.acked_seq)
        with self._state_lock:
            if isinstance(reply, Nack):
                name = _status_name(reply.status)
                self._nacks[name] = self._nacks.get(name, 0) + 1
            is_arm = reply.acked_seq == self._arm_seq
            if is_arm:
                self._arm_seq = None
        if waiter is not None:
            waiter.reply = reply
            waiter.event.set()
        if is_arm and isinstance(reply, Ack):
            self._ready.set()

    def _on_telemetry(self, tel: Telemetry, seq: int | None) -> None:
        """A TELEMETRY frame; ``seq`` its sequence number when not counted yet."""
        now_ns = time.monotonic_ns()
        reboot = False
        with self._state_lock:
            if seq is not None:
                last = self._last_board_seq
                if last is not None:
                    self._frames_lost += (seq - last - 1) & 0xFF
                self._last_board_seq = seq
            prev = self._prev_telemetry
            if prev is not None and (tel.millis_ms - prev.millis_ms) % _U32_MOD > _U32_MOD // 2:
                # The board's clock went back without a HELLO we could read: it rebooted, and
                # this is the new boot's first frame.
                self._board_resets += 1
                self._count_from_boot = True
                prev = None
                reboot = True
            self._telemetry = tel
            self._telemetry_mono_s = now_ns / 1e9
            self._prev_telemetry = tel
            if prev is None:
                self._velocity_window.clear()
                if self._count_from_boot:
                    # The board's counters started at 0 when it booted.
                    self._count_from_boot = False
                    self._integrate(_BOOT, tel, tel.millis_ms, now_ns)
            else:
                self._integrate(prev, tel, (tel.millis_ms - prev.millis_ms) % _U32_MOD, now_ns)
        if reboot:
            self._configure()

    def _integrate(self, prev: Telemetry, tel: Telemetry, dt_ms: int, now_ns: int) -> None:
        """Midpoint-yaw differential-drive integration of one telemetry interval.

        Speeds are taken over the last ``velocity_window_s`` of board time rather than one
        20 ms interval, where a single encoder count would swing them by a lot.
        """
        d_left_m = _wrap_int32(tel.left_count - prev.left_count) * self._m_per_tick
        d_right_m = _wrap_int32(tel.right_count - prev.right_count) * self._m_per_tick
        ds_m = (d_left_m + d_right_m) / 2.0
        dyaw_rad = (d_right_m - d_left_m) / self._wheel_base_m
        _, _, x_m, y_m, yaw_rad, _, _, left_m, right_m, _, _ = self._odometry_state
        mid_yaw = yaw_rad + dyaw_rad / 2.0
        left_m += d_left_m
        right_m += d_right_m
        window = self._velocity_window
        board_ms = (window[-1][0] + dt_ms) if window else dt_ms
        window.append((board_ms, left_m, right_m))
        while len(window) > 2 and board_ms - window[1][0] >= self._velocity_window_ms:
            window.popleft()
        span_s = (board_ms - window[0][0]) / 1000.0
        if span_s > 0:
            left_mps = (left_m - window[0][1]) / span_s
            right_mps = (right_m - window[0][2]) / span_s
        else:
            left_mps = right_mps = 0.0
        # WheelOdometry's fields, in its order (built into one when read).
        self._odometry_state = (
            now_ns,
            tel.millis_ms,
            x_m + ds_m * math.cos(mid_yaw),
            y_m + ds_m * math.sin(mid_yaw),
            wrap_angle(yaw_rad + dyaw_rad),
            (left_mps + right_mps) / 2.0,
            (right_mps - left_mps) / self._wheel_base_m,
            left_m,
            right_m,
            left_mps / self._wheel_radius_m,
            right_mps / self._wheel_radius_m,
        )
        self._odometry = None


def _odometry_fields(odo: WheelOdometry) -> tuple[Any, ...]:
    """``odo``'s fields in declaration order (``WheelOdometry(*_odometry_fields(odo)) == odo``)."""
    return tuple(getattr(odo, f.name) for f in fields(WheelOdometry))



def _status_name(status: int) -> str:
    try:
        return NackStatus(status).name
    except ValueError:
        return f"status_{status}"
