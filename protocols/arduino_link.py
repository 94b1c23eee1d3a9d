"""Arduino serial link: frames between the robot's host (Raspberry Pi) and its Uno.

Pure data, no I/O. The byte-level specification is ``docs/arduino-link.md``; the firmware's
``robots/firmware/link.c`` implements the same layout and both are checked against
``protocols/golden/arduino_frames.json``.

Wire format, one frame::

    raw     = [type u8][seq u8][payload ...][crc16 u16 little-endian]
    on wire = COBS(raw) 0x00

The CRC is CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, not reflected, no final xor; check
value 0x29B1 over ASCII ``123456789``) computed over ``type``, ``seq`` and ``payload``. All
multi-byte fields are little-endian, like the AVR.
"""

from __future__ import annotations

import binascii
import enum
import struct
from collections.abc import Iterable
from dataclasses import dataclass, fields
from typing import ClassVar

from protocols.cobs import cobs_decode, cobs_decode_short, cobs_encode
from protocols.errors import DecodeError, ProtocolError

__all__ = [
    "MAX_ENCODED_FRAME_BYTES",
    "MAX_RAW_FRAME_BYTES",
    "MAX_TTL_MS",
    "PROTOCOL_VERSION",
    "Ack",
    "Arm",
    "Estop",
    "Frame",
    "FrameDecoder",
    "FrameType",
    "FrameValueError",
    "Hello",
    "Nack",
    "NackStatus",
    "Ping",
    "ReceivedFrame",
    "ResetCause",
    "SetParams",
    "SetWheels",
    "Telemetry",
    "TelemetryFlags",
    "cobs_decode",
    "cobs_encode",
    "crc16_ccitt_false",
    "decode_frame",
    "encode_frame",
    "encode_set_wheels",
    "frame_from_fields",
    "frame_to_fields",
]

PROTOCOL_VERSION = 1
"""Sent in HELLO; bumped on any incompatible change of the frame layouts below."""

MAX_TTL_MS = 300
"""The board never lets a SET_WHEELS run longer than this, whatever ttl the host asks for."""

MAX_RAW_FRAME_BYTES = 32
"""Largest un-encoded frame (type + seq + payload + crc) either end accepts."""

MAX_ENCODED_FRAME_BYTES = MAX_RAW_FRAME_BYTES + 1
"""Largest COBS-encoded frame without its 0x00 delimiter (one overhead byte below 254 bytes)."""


class FrameValueError(ProtocolError, ValueError):
    """A frame was built with a field outside its wire range (a programming error)."""


class FrameType(enum.IntEnum):
    """Frame type byte. Host→board types have bit 7 clear, board→host types have it set."""

    SET_WHEELS = 0x01
    SET_PARAMS = 0x02
    ARM = 0x03
    ESTOP = 0x04
    PING = 0x05
    HELLO = 0x81
    TELEMETRY = 0x82
    ACK = 0x83
    NACK = 0x84


class ResetCause(enum.IntFlag):
    """Reset cause bits of the AVR's MCUSR register, reported unchanged in HELLO."""

    POWER_ON = 0x01
    EXTERNAL = 0x02
    BROWN_OUT = 0x04
    WATCHDOG = 0x08


class TelemetryFlags(enum.IntFlag):
    """Board state bits reported in every TELEMETRY frame."""

    ARMED = 0x01
    WATCHDOG_TRIPPED = 0x02
    ESTOP_LATCHED = 0x04
    SATURATED = 0x08
    HW_WATCHDOG_RESET = 0x10


class NackStatus(enum.IntEnum):
    """Status byte of an ACK (always ``OK``) or NACK (the reason the command was refused)."""

    OK = 0
    UNKNOWN_TYPE = 1
    BAD_LENGTH = 2
    BAD_VALUE = 3
    NOT_ARMED = 4
    ESTOP_LATCHED = 5


_ARMED = TelemetryFlags.ARMED.value
_WATCHDOG_TRIPPED = TelemetryFlags.WATCHDOG_TRIPPED.value
_ESTOP_LATCHED = TelemetryFlags.ESTOP_LATCHED.value
_SATURATED = TelemetryFlags.SATURATED.value


def _check_range(name: str, value: int, low: int, high: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high:
        raise FrameValueError(f"{name}={value!r} outside [{low}, {high}]")


_RANGES = {
    "B": (0, 0xFF),
    "H": (0, 0xFFFF),
    "h": (-0x8000, 0x7FFF),
    "I": (0, 0xFFFFFFFF),
    "i": (-0x80000000, 0x7FFFFFFF),
}


@dataclass(frozen=True)
class Frame:
    """Base of every frame; subclasses declare ``TYPE`` and the payload's struct ``LAYOUT``.

    ``LAYOUT`` holds one struct code per dataclass field, in field order; it is the whole
    payload, so a frame's payload length is fixed by its type.
    """

    TYPE: ClassVar[FrameType]
    LAYOUT: ClassVar[str] = ""

    def __post_init__(self) -> None:
        for name, low, high in _layout(type(self)).checks:
            value = getattr(self, name)
            # Exact ints in range take the short way; anything else gets the full check (and
            # its error message).
            if type(value) is not int or not low <= value <= high:
                _check_range(name, value, low, high)

    def payload(self) -> bytes:
        """The payload bytes (little-endian fields in declaration order)."""
        layout = _layout(type(self))
        return layout.struct.pack(*(getattr(self, name) for name in layout.names))


@dataclass(frozen=True)
class _Layout:
    """What a frame class's ``LAYOUT`` implies, worked out once per class (frames are built
    and parsed 70 times a second on the robot's reader and control threads).

    ``raw`` is the whole un-encoded frame: type, seq, the payload and the CRC.
    """

    raw: struct.Struct
    struct: struct.Struct
    names: tuple[str, ...]
    checks: tuple[tuple[str, int, int], ...]


_LAYOUTS: dict[type[Frame], _Layout] = {}


def _layout(cls: type[Frame]) -> _Layout:
    layout = _LAYOUTS.get(cls)
    if layout is None:
        names = tuple(f.name for f in fields(cls))
        if len(names) != len(cls.LAYOUT):
            raise ValueError(f"{cls.__name__}: LAYOUT {cls.LAYOUT!r} does not match its fields")
        checks = tuple((name, *_RANGES[code]) for name, code in zip(names, cls.LAYOUT,
                                                                   strict=True))
        layout = _Layout(struct.Struct("<BB" + cls.LAYOUT + "H"), struct.Struct("<" + cls.LAYOUT),
                         names, checks)
        _LAYOUTS[cls] = layout
    return layout


@dataclass(frozen=True)
class SetWheels(Frame):
    """Host→board: wheel angular speed setpoints.

    Attributes:
        left_mradps: left wheel setpoint in milliradians per second (int16, ±32.767 rad/s);
            positive drives the robot forward.
        right_mradps: right wheel setpoint, same unit.
        ttl_ms: how long the setpoint stays valid; the board uses ``min(ttl_ms, watchdog_ms,
            300)``, and ``0`` means "the watchdog period".
    """

    TYPE: ClassVar[FrameType] = FrameType.SET_WHEELS
    LAYOUT: ClassVar[str] = "hhH"
    left_mradps: int
    right_mradps: int
    ttl_ms: int


@dataclass(frozen=True)
class SetParams(Frame):
    """Host→board: encoder resolution, wheel-speed PID gains and the motor watchdog period.

    Gains are unsigned Q8.8 fixed point (value = raw / 256) in PWM counts (0..255 full scale)
    per rad/s of speed error (``kp``), per rad of integrated error (``ki``, i.e. per rad/s·s),
    per rad/s² of error derivative (``kd``) and per rad/s of setpoint (feed-forward ``kff``).

    Attributes:
        ticks_per_rev: encoder counts per wheel revolution as the board counts them (> 0).
        kp_q8, ki_q8, kd_q8, kff_q8: gains, Q8.8.
        watchdog_ms: motor watchdog period; the board clamps it to 1..300 ms.
    """

    TYPE: ClassVar[FrameType] = FrameType.SET_PARAMS
    LAYOUT: ClassVar[str] = "HHHHHH"
    ticks_per_rev: int
    kp_q8: int
    ki_q8: int
    kd_q8: int
    kff_q8: int
    watchdog_ms: int


@dataclass(frozen=True)
class Arm(Frame):
    """Host→board: clear the watchdog and ESTOP latches and accept SET_WHEELS again."""

    TYPE: ClassVar[FrameType] = FrameType.ARM


@dataclass(frozen=True)
class Estop(Frame):
    """Host→board: stop both motors now and latch the stop until the next ARM."""

    TYPE: ClassVar[FrameType] = FrameType.ESTOP


@dataclass(frozen=True)
class Ping(Frame):
    """Host→board: liveness probe, answered by an ACK carrying its seq; motors unaffected."""

    TYPE: ClassVar[FrameType] = FrameType.PING


@dataclass(frozen=True)
class Hello(Frame):
    """Board→host boot banner, sent once on every boot.

    Attributes:
        protocol_version: :data:`PROTOCOL_VERSION` of the firmware.
        fw_major, fw_minor, fw_patch: firmware version.
        reset_flags: :class:`ResetCause` bits (MCUSR); 0 if the bootloader hid them.
    """

    TYPE: ClassVar[FrameType] = FrameType.HELLO
    LAYOUT: ClassVar[str] = "BBBBB"
    protocol_version: int
    fw_major: int
    fw_minor: int
    fw_patch: int
    reset_flags: int

    @property
    def reset_causes(self) -> tuple[str, ...]:
        """Lower-case names of the reset causes set in ``reset_flags`` (may be empty)."""
        return tuple(
            cause.name.lower() for cause in ResetCause if cause.name and self.reset_flags & cause
        )


@dataclass(frozen=True)
class Telemetry(Frame):
    """Board→host state, sent at 50 Hz.

    Attributes:
        millis_ms: board time since boot in ms (u32, wraps after ~49.7 days).
        left_count, right_count: cumulative encoder counts since boot (int32, wrapping),
            positive forward.
        left_pwm, right_pwm: motor drive applied, -255..255 (int16 on the wire).
        flags: :class:`TelemetryFlags` bits.
    """

    TYPE: ClassVar[FrameType] = FrameType.TELEMETRY
    LAYOUT: ClassVar[str] = "IiihhB"
    millis_ms: int
    left_count: int
    right_count: int
    left_pwm: int
    right_pwm: int
    flags: int

    # The flags are tested against plain ints: ``int & IntFlag`` builds an enum member, which
    # costs more than the rest of a status snapshot (read on every control tick).

    @property
    def armed(self) -> bool:
        """The board accepts SET_WHEELS."""
        return bool(self.flags & _ARMED)

    @property
    def watchdog_tripped(self) -> bool:
        """The motor watchdog stopped the motors; latched until ARM."""
        return bool(self.flags & _WATCHDOG_TRIPPED)

    @property
    def estop_latched(self) -> bool:
        """An ESTOP stopped the motors; latched until ARM."""
        return bool(self.flags & _ESTOP_LATCHED)

    @property
    def saturated(self) -> bool:
        """At least one motor is at full PWM in the last control period."""
        return bool(self.flags & _SATURATED)


@dataclass(frozen=True)
class Ack(Frame):
    """Board→host: the command with seq ``acked_seq`` was accepted (``status`` is 0)."""

    TYPE: ClassVar[FrameType] = FrameType.ACK
    LAYOUT: ClassVar[str] = "BB"
    acked_seq: int
    status: int


@dataclass(frozen=True)
class Nack(Frame):
    """Board→host: the command with seq ``acked_seq`` was refused for :class:`NackStatus`."""

    TYPE: ClassVar[FrameType] = FrameType.NACK
    LAYOUT: ClassVar[str] = "BB"
    acked_seq: int
    status: int


_FRAME_CLASSES: dict[int, type[Frame]] = {
    cls.TYPE: cls
    for cls in (SetWheels, SetParams, Arm, Estop, Ping, Hello, Telemetry, Ack, Nack)
}


@dataclass(frozen=True)
class ReceivedFrame:
    """A decoded frame with the sender's sequence number (u8, wrapping)."""

    seq: int
    frame: Frame


def crc16_ccitt_false(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final xor.

    The standard library's ``binascii.crc_hqx`` is this CRC when started from 0xFFFF (the
    golden vectors in ``protocols/golden/`` check it against the firmware's own C code).
    """
    return binascii.crc_hqx(data, 0xFFFF)


def encode_frame(frame: Frame, seq: int) -> bytes:
    """Encode ``frame`` with sequence number ``seq`` (0..255) into wire bytes, delimiter included."""
    _check_range("seq", seq, 0, 0xFF)
    layout = _layout(type(frame))
    return _wire(layout.raw, frame.TYPE, seq, *(getattr(frame, name) for name in layout.names))


_SET_WHEELS_RAW = _layout(SetWheels).raw


def encode_set_wheels(left_mradps: int, right_mradps: int, ttl_ms: int, seq: int) -> bytes:
    """``encode_frame(SetWheels(left_mradps, right_mradps, ttl_ms), seq)`` without building
    the frame (the control loop sends one every tick).

    Raises:
        FrameValueError: a value outside its wire range.
    """
    try:
        return _wire(_SET_WHEELS_RAW, FrameType.SET_WHEELS, seq, left_mradps, right_mradps,
                     ttl_ms)
    except struct.error:
        SetWheels(left_mradps, right_mradps, ttl_ms)  # raises, naming the field
        _check_range("seq", seq, 0, 0xFF)
        raise


def _wire(raw: struct.Struct, *values: int) -> bytes:
    """COBS(type, seq, payload, CRC) and the delimiter; ``values`` without the CRC."""
    frame = bytearray(raw.pack(*values, 0))
    crc = binascii.crc_hqx(memoryview(frame)[:-2], 0xFFFF)
    frame[-2] = crc & 0xFF
    frame[-1] = crc >> 8
    return cobs_encode(frame) + b"\x00"


def decode_frame(data: bytes | bytearray) -> ReceivedFrame:
    """Decode one COBS-encoded frame (a trailing 0x00 delimiter is allowed).

    Raises:
        DecodeError: with reason ``"oversized"``, ``"cobs"``, ``"truncated"``, ``"crc"``,
            ``"unknown_type"`` or ``"length"``.
    """
    body = data[:-1] if data[-1:] == b"\x00" else data
    if len(body) > MAX_ENCODED_FRAME_BYTES:
        raise DecodeError(f"frame of {len(body)} encoded bytes is too long", reason="oversized")
    raw = cobs_decode_short(body)
    if len(raw) < 4:
        raise DecodeError(f"frame of {len(raw)} bytes is shorter than 4", reason="truncated")
    if raw[-2] | raw[-1] << 8 != binascii.crc_hqx(memoryview(raw)[:-2], 0xFFFF):
        raise DecodeError("frame CRC mismatch", reason="crc")
    cls = _FRAME_CLASSES.get(raw[0])
    if cls is None:
        raise DecodeError(f"unknown frame type 0x{raw[0]:02x}", reason="unknown_type")
    layout = _layout(cls)
    if len(raw) != layout.raw.size:
        raise DecodeError(
            f"{cls.TYPE.name} payload of {len(raw) - 4} bytes, expected {layout.struct.size}",
            reason="length",
        )
    _, seq, *values, _ = layout.raw.unpack(raw)
    # Unpacked with the layout's own codes, every value is in its wire range: the frame is
    # filled in without the range check of __post_init__ (and the two objects without the
    # per-field setattr of a frozen dataclass).
    frame = object.__new__(cls)
    frame.__dict__.update(zip(layout.names, values, strict=True))
    received = object.__new__(ReceivedFrame)
    received.__dict__.update(seq=seq, frame=frame)
    return received


def frame_to_fields(frame: Frame) -> dict[str, int]:
    """The frame's fields as a plain dict (the golden-vector representation)."""
    return {f.name: getattr(frame, f.name) for f in fields(frame)}


def frame_from_fields(type_name: str, values: dict[str, int]) -> Frame:
    """Build a frame from its :class:`FrameType` name and field dict.

    Raises:
        FrameValueError: unknown type name, missing/extra field or a value out of range.
    """
    try:
        cls = _FRAME_CLASSES[FrameType[type_name]]
    except KeyError:
        raise FrameValueError(f"unknown frame type {type_name!r}") from None
    names = {f.name for f in fields(cls)}
    if set(values) != names:
        raise FrameValueError(f"{type_name} needs fields {sorted(names)}, got {sorted(values)}")
    return cls(**values)


class FrameDecoder:
    """Incremental decoder: feed it bytes as they arrive, get the complete valid frames back.

    Bytes are collected up to each 0x00 delimiter. A frame that fails to decode (garbage, bad
    CRC, bad COBS block, a dropped byte, unknown type, wrong length) or grows beyond
    :data:`MAX_ENCODED_FRAME_BYTES` is discarded up to the next delimiter and counted under its
    reason in :attr:`rejected`; decoding resumes with the next frame. Empty frames (two
    delimiters in a row) are how a sender flushes the line and are not counted. ``feed`` never
    raises on any input.
    """

    def __init__(self) -> None:
        self._buffer = bytearray()
        self._overflowed = False
        self.frames_ok = 0
        """Frames decoded successfully since construction."""
        self.rejected: dict[str, int] = {}
        """Rejected frames by :attr:`DecodeError.reason`."""
        self.last_error: DecodeError | None = None
        """The most recent rejection."""

    @property
    def resyncs(self) -> int:
        """How many times the decoder discarded bytes up to the next delimiter."""
        return sum(self.rejected.values())

    def reset(self) -> None:
        """Drop any partial frame (e.g. after reopening the port); counters are kept."""
        self._buffer.clear()
        self._overflowed = False

    def _reject(self, error: DecodeError) -> None:
        self.rejected[error.reason] = self.rejected.get(error.reason, 0) + 1
        self.last_error = error

    def feed(self, data: Iterable[int] | bytes | bytearray) -> list[ReceivedFrame]:
        """Consume ``data``; return the frames completed by it, in order of arrival."""
        frames: list[ReceivedFrame] = []
        # Split at the delimiters rather than walking byte by byte: every piece but the last
        # ends a frame, the last one is the start of the next (usually empty).
        *complete, tail = bytes(data).split(b"\x00")
        for piece in complete:
            if not self._buffer and not self._overflowed and 0 < len(piece) <= (
                    MAX_ENCODED_FRAME_BYTES):
                # The usual case, a whole frame in one read: decoded without the copy.
                try:
                    frames.append(decode_frame(piece))
                    self.frames_ok += 1
                except DecodeError as error:
                    self._reject(error)
                continue
            if piece:
                self._collect(piece)
            if self._overflowed:
                self._overflowed = False
                continue
            if not self._buffer:
                continue
            try:
                frames.append(decode_frame(self._buffer))
                self.frames_ok += 1
            except DecodeError as error:
                self._reject(error)
            self._buffer.clear()
        if tail:
            self._collect(tail)
        return frames

    def _collect(self, piece: bytes) -> None:
        """Append zero-free bytes to the current frame, discarding a frame grown too long."""
        if self._overflowed:
            return
        if len(self._buffer) + len(piece) > MAX_ENCODED_FRAME_BYTES:
            self._overflowed = True
            self._buffer.clear()
            self._reject(DecodeError("frame longer than the maximum", reason="oversized"))
            return
        self._buffer += piece
