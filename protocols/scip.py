"""SCIP 2.0, the serial protocol of the Hokuyo URG-04LX laser scanner: pure data, no I/O.

A command is one ASCII line, ``<code><fixed-width parameters><tag>\\n``. Every reply is::

    <echo of the command line>\\n
    <status: 2 chars><checksum>\\n
    <payload line><checksum>\\n      (zero or more)
    \\n                              (a blank line ends the reply)

The checksum of a line is ``(sum(bytes) & 0x3F) + 0x30``. Information replies (``VV``, ``PP``,
``II``) carry ``KEY:value;<checksum>`` lines whose checksum excludes the ``;``. Scan replies
(``MD``/``MS`` with status ``99``, ``GD``/``GS`` with status ``00``) carry a 4-character time
stamp line, then the measurements encoded in 2 or 3 characters each, cut into lines of at most 64
characters; a value may straddle two lines, so the lines are joined before decoding.

Every decoder here raises :class:`protocols.errors.DecodeError` (with a ``reason``) on any
malformed, truncated or checksum-failing input, and nothing else. Encoders raise ``ValueError``
for arguments outside the protocol's ranges: those are programming errors, not wire errors.

Size: Long because it is the whole SCIP 2.0 subset both sides speak (the driver and the virtual
URG-04LX): every command's encoder and every reply's decoder in one place, so the two sides
cannot drift apart. Each function is short and stands alone.
"""

from __future__ import annotations

import functools
import math
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from protocols.errors import DecodeError

__all__ = [
    "DATA_LINE_CHARS",
    "DEFAULT_PARAMETERS",
    "ERROR_CODE_MEANINGS",
    "INFO_COMMANDS",
    "MAX_TAG_CHARS",
    "MIN_VALID_RANGE_MM",
    "TIMESTAMP_MODULUS_MS",
    "Reply",
    "ScanReply",
    "SensorParameters",
    "build_bm",
    "build_command",
    "build_gd",
    "build_ii",
    "build_md",
    "build_pp",
    "build_qt",
    "build_rs",
    "build_tm",
    "build_vv",
    "checksum",
    "decode_info",
    "decode_parameters",
    "decode_scan",
    "decode_time_reply",
    "decode_timestamp",
    "decode_value",
    "decode_values",
    "encode_info_reply",
    "encode_parameters",
    "encode_reply",
    "encode_scan_reply",
    "encode_timestamp",
    "encode_value",
    "encode_values",
    "error_code_meaning",
    "expected_value_count",
    "find_reply_end",
    "is_error_reading",
    "parse_reply",
    "status_is_ok",
    "status_meaning",
]

#: Data characters per payload line; a longer block continues on the next line.
DATA_LINE_CHARS = 64
#: Longest string tag a command may carry.
MAX_TAG_CHARS = 16
#: Readings below this are the sensor's error codes (0..19), not distances.
MIN_VALID_RANGE_MM = 20
#: The sensor's time stamp is a 24-bit millisecond counter.
TIMESTAMP_MODULUS_MS = 1 << 24
#: Commands whose payload lines are ``KEY:value;<checksum>``.
INFO_COMMANDS = frozenset({"VV", "PP", "II"})

_ENCODING_OFFSET = 0x30
_VALID_DATA_CHARS = bytes(range(0x30, 0x70))
_TAG_CHARS = bytes(range(0x21, 0x7F))
_SCAN_COMMANDS = frozenset({"MD", "MS", "GD", "GS"})
_MD_ECHO_CHARS = 15  # MD + start(4) + end(4) + cluster(2) + interval(1) + scans(2)
_GD_ECHO_CHARS = 12  # GD + start(4) + end(4) + cluster(2)
_TIMESTAMP_CHARS = 4

#: Meaning of the URG-04LX's error codes, reported in place of a distance (mm < 20).
ERROR_CODE_MEANINGS: dict[int, str] = {
    0: "possibly an object at 22 m",
    1: "reflected light has low intensity",
    2: "reflected light has low intensity",
    6: "other error",
    7: "distance data on the preceding and succeeding steps have errors",
    8: "intensity difference of two waves",
    9: "the same step had an error in the last two scans",
    18: "error reading due to a strongly reflective object",
    19: "non-measurable step",
}

_COMMON_STATUS: dict[str, str] = {
    "00": "command received without error",
    "0A": "unable to create transmission data or reply internally",
    "0B": "buffer shortage, or the command is already being processed",
    "0C": "command with insufficient parameters (1)",
    "0D": "undefined command (1)",
    "0E": "undefined command (2)",
    "0F": "command with insufficient parameters (2)",
    "0G": "string tag longer than 16 characters",
    "0H": "string tag has invalid characters",
    "0I": "sensor is in firmware update mode",
}

_SCAN_STATUS: dict[str, str] = {
    "01": "starting step has a non-numeric value",
    "02": "end step has a non-numeric value",
    "03": "cluster count has a non-numeric value",
    "04": "end step is out of range",
    "05": "end step is smaller than starting step",
    "06": "scan interval has a non-numeric value",
    "07": "number of scans has a non-numeric value",
    "10": "laser is off",
    "98": "resumed after confirming normal laser operation",
    "99": "scan data follows",
}

# TM, SS, CR and HS as C-42-03320B sections 8.6 to 8.9 give them.
_TM_STATUS: dict[str, str] = {
    "01": "invalid control code",
    "02": "time-adjust mode is already on",
    "03": "time-adjust mode is already off",
    "04": "time requested while time-adjust mode is off",
}

_SS_STATUS: dict[str, str] = {
    "01": "bit rate has a non-numeric value",
    "02": "invalid bit rate",
    "03": "sensor is already running at that bit rate",
    "04": "not compatible with the sensor model",
}

_CR_STATUS: dict[str, str] = {
    "01": "invalid speed ratio",
    "02": "speed ratio is out of range",
    "03": "motor is already running at that speed",
    "04": "incompatible with the sensor model",
}

_HS_STATUS: dict[str, str] = {
    "01": "parameter error",
    "02": "already running in that mode",
    "03": "incompatible with the sensor model",
}

_COMMAND_STATUS: dict[str, dict[str, str]] = {
    "BM": {"01": "unable to control the laser", "02": "laser is already on"},
    "MD": _SCAN_STATUS,
    "MS": _SCAN_STATUS,
    "GD": _SCAN_STATUS,
    "GS": _SCAN_STATUS,
    "TM": _TM_STATUS,
    "SS": _SS_STATUS,
    "CR": _CR_STATUS,
    "HS": _HS_STATUS,
}


def checksum(data: bytes) -> int:
    """The SCIP checksum character of ``data``: ``(sum & 0x3F) + 0x30``, as a byte value."""
    return (sum(data) & 0x3F) + _ENCODING_OFFSET


# --------------------------------------------------------------------------- value coding


def encode_value(value: int, width: int) -> bytes:
    """Encode a non-negative integer in ``width`` 6-bit characters (most significant first).

    Raises:
        ValueError: ``width`` is not 1..4 or ``value`` does not fit in ``6 * width`` bits.
    """
    if not 1 <= width <= 4:
        raise ValueError(f"SCIP encoding width must be 1..4 characters, got {width}")
    if not 0 <= value < 1 << (6 * width):
        raise ValueError(f"value {value} does not fit in {width} SCIP characters")
    return bytes(((value >> (6 * i)) & 0x3F) + _ENCODING_OFFSET for i in range(width - 1, -1, -1))


def encode_values(values: Sequence[int], width: int) -> bytes:
    """Encode a sequence of integers, ``width`` characters each, as one contiguous block."""
    return b"".join(encode_value(v, width) for v in values)


def _check_data_chars(data: bytes) -> None:
    if data.translate(None, _VALID_DATA_CHARS):
        raise DecodeError("SCIP data has a character outside 0x30..0x6F", reason="malformed")


def decode_value(data: bytes) -> int:
    """Decode one value of ``len(data)`` 6-bit characters (each char − 0x30)."""
    if not 1 <= len(data) <= 4:
        raise DecodeError(f"SCIP value of {len(data)} characters", reason="malformed")
    _check_data_chars(data)
    value = 0
    for char in data:
        value = (value << 6) | (char - _ENCODING_OFFSET)
    return value


def decode_values(data: bytes, width: int) -> list[int]:
    """Decode a joined data block of ``width``-character values (2 for MS/GS, 3 for MD/GD).

    Raises:
        DecodeError: the block length is not a multiple of ``width`` (reason ``truncated``)
            or it holds a character outside the encoding (reason ``malformed``).
    """
    return list(_decode_block(data, width))


def _decode_block(data: bytes, width: int) -> tuple[int, ...]:
    """:func:`decode_values` as a tuple, without a Python step per value.

    The block's characters, each minus 0x30, are read as one big-endian integer in which
    every value owns ``width`` bytes (a 3-character value padded to 4 bytes); masking out
    each byte's 6 bits and shifting them together packs every value into the low bits of its
    own bytes, which ``struct`` then reads. It runs once a scan (682 values at 10 Hz) on a
    Raspberry Pi 2B, where a Python step per value was the largest part of a scan's cost.
    """
    if width not in (2, 3):
        raise DecodeError(f"scan data width {width} is not 2 or 3", reason="malformed")
    if len(data) % width:
        raise DecodeError(
            f"scan data of {len(data)} characters is not a multiple of {width}",
            reason="truncated",
        )
    _check_data_chars(data)
    count = len(data) // width
    if not count:
        return ()
    digits = data.translate(_MINUS_OFFSET)
    high, middle, low, unpack = _block_masks(count, width)
    if width == 3:
        # (a, b, c) -> bytes (0, a, b, c): a << 12 | b << 6 | c is then the low 18 bits.
        padded = bytearray(4 * count)
        padded[1::4] = digits[0::3]
        padded[2::4] = digits[1::3]
        padded[3::4] = digits[2::3]
        block = int.from_bytes(padded, "big")
        packed = (block & low) | ((block & middle) >> 2) | ((block & high) >> 4)
        return unpack(packed.to_bytes(4 * count, "big"))
    # (a, b) -> a << 6 | b, the low 12 bits of the two bytes.
    block = int.from_bytes(digits, "big")
    packed = (block & low) | ((block & high) >> 2)
    return unpack(packed.to_bytes(2 * count, "big"))


_MINUS_OFFSET = bytes((c - _ENCODING_OFFSET) & 0xFF for c in range(256))
"""A ``bytes.translate`` table taking every data character to its 6-bit value."""


@functools.lru_cache(maxsize=8)
def _block_masks(count: int, width: int) -> tuple[int, int, int, Callable[[bytes], tuple[int, ...]]]:
    """The masks of :func:`_decode_block` for ``count`` values, and the ``struct`` reading
    them: (high, middle, low, unpack); for 2-character values ``middle`` is unused."""
    if width == 3:
        group = (b"\x00\x3f\x00\x00", b"\x00\x00\x3f\x00", b"\x00\x00\x00\x3f")
        code = "I"
    else:
        group = (b"\x3f\x00", b"\x00\x00", b"\x00\x3f")
        code = "H"
    high, middle, low = (int.from_bytes(g * count, "big") for g in group)
    return high, middle, low, struct.Struct(f">{count}{code}").unpack


def encode_timestamp(timestamp_ms: int) -> bytes:
    """Encode a time stamp (ms) as 4 characters; it wraps at 2**24 ms like the sensor's timer."""
    return encode_value(timestamp_ms % TIMESTAMP_MODULUS_MS, _TIMESTAMP_CHARS)


def decode_timestamp(data: bytes) -> int:
    """Decode a 4-character time stamp to milliseconds of the sensor's 24-bit timer."""
    if len(data) != _TIMESTAMP_CHARS:
        raise DecodeError(f"time stamp of {len(data)} characters, expected 4", reason="malformed")
    return decode_value(data)


def is_error_reading(range_mm: int) -> bool:
    """True if a reading is one of the sensor's error codes (< 20 mm), i.e. no return."""
    return range_mm < MIN_VALID_RANGE_MM


def error_code_meaning(code: int) -> str:
    """Human-readable meaning of an error code reported in place of a distance."""
    if not 0 <= code < MIN_VALID_RANGE_MM:
        return f"not an error code: {code} mm is a distance"
    return ERROR_CODE_MEANINGS.get(code, "other error")


# --------------------------------------------------------------------------- commands


def _check_tag(tag: str) -> bytes:
    raw = tag.encode("ascii", errors="replace")
    if len(raw) > MAX_TAG_CHARS or raw.translate(None, _TAG_CHARS):
        raise ValueError(f"SCIP tag must be at most 16 printable ASCII characters, got {tag!r}")
    return raw


def build_command(code: str, params: str = "", tag: str = "") -> bytes:
    """A command line: two-letter ``code``, its fixed-width ``params``, a string ``tag``, LF.

    The tag is echoed back by the sensor, which lets a reader pair replies with requests.
    """
    if len(code) != 2 or not code.isascii() or not code.isupper():
        raise ValueError(f"SCIP command code must be two upper-case letters, got {code!r}")
    if not params.isascii() or "\n" in params or "\r" in params:
        raise ValueError(f"SCIP parameters must be ASCII on one line, got {params!r}")
    return code.encode("ascii") + params.encode("ascii") + _check_tag(tag) + b"\n"


def build_vv(tag: str = "") -> bytes:
    """``VV``: version information (vendor, product, firmware, protocol, serial)."""
    return build_command("VV", tag=tag)


def build_pp(tag: str = "") -> bytes:
    """``PP``: sensor parameters (range limits, step geometry, motor speed)."""
    return build_command("PP", tag=tag)


def build_ii(tag: str = "") -> bytes:
    """``II``: sensor state (laser, motor speed, measurement mode, timer)."""
    return build_command("II", tag=tag)


def build_bm(tag: str = "") -> bytes:
    """``BM``: switch the laser on."""
    return build_command("BM", tag=tag)


def build_qt(tag: str = "") -> bytes:
    """``QT``: stop continuous scanning and switch the laser off."""
    return build_command("QT", tag=tag)


def build_rs(tag: str = "") -> bytes:
    """``RS``: reset the sensor to its power-on state (laser off, settings restored)."""
    return build_command("RS", tag=tag)


def build_tm(control: int, tag: str = "") -> bytes:
    """``TM``: time-adjust mode on (``0``), read the sensor's timer (``1``), mode off (``2``).

    While the mode is on the laser is off and the sensor takes no other command (section 8.6).
    """
    if control not in (0, 1, 2):
        raise ValueError(f"TM control code must be 0, 1 or 2, got {control}")
    return build_command("TM", str(control), tag)


def decode_time_reply(reply: Reply) -> int:
    """The sensor's 24-bit timer (ms) from a ``TM1`` reply.

    Raises:
        DecodeError: reason ``status`` for a status other than ``00``, ``malformed`` for a
            reply that is not a ``TM1`` answer or has no 4-character time line.
    """
    if reply.command != "TM" or reply.echo[2:3] != b"1":
        raise DecodeError(f"not a TM1 reply: {reply.echo[:16]!r}", reason="malformed")
    if reply.status != "00":
        raise DecodeError(
            f"TM1 failed: {reply.status} ({status_meaning('TM', reply.status)})", reason="status"
        )
    if len(reply.lines) != 1:
        raise DecodeError(f"TM1 reply with {len(reply.lines)} time lines", reason="malformed")
    return decode_timestamp(reply.lines[0])


def _check_steps(start_step: int, end_step: int, cluster_count: int) -> None:
    if not 0 <= start_step <= end_step <= 9999:
        raise ValueError(f"steps must satisfy 0 <= start <= end <= 9999: {start_step}, {end_step}")
    if not 0 <= cluster_count <= 99:
        raise ValueError(f"cluster count must be 0..99, got {cluster_count}")


def _scan_code(prefix: str, encoding_chars: int) -> str:
    if encoding_chars not in (2, 3):
        raise ValueError(f"encoding_chars must be 2 (S) or 3 (D), got {encoding_chars}")
    return prefix + ("D" if encoding_chars == 3 else "S")


def build_md(
    *,
    start_step: int,
    end_step: int,
    cluster_count: int = 1,
    scan_interval: int = 0,
    num_scans: int = 0,
    tag: str = "",
    encoding_chars: int = 3,
) -> bytes:
    """``MD`` (3-char) or ``MS`` (2-char): continuous scanning.

    Args:
        start_step, end_step: first and last step measured (URG-04LX: 44..725 measurable).
        cluster_count: adjacent steps merged into one reading (the minimum); 0 or 1 = none.
        scan_interval: scans skipped between two transmitted scans (0 = send every scan).
        num_scans: scans to send, 1..99; 0 = until ``QT``.
        tag: echoed string, at most 16 printable characters.
        encoding_chars: 3 for ``MD`` (up to 262 m), 2 for ``MS`` (up to 4095 mm).
    """
    _check_steps(start_step, end_step, cluster_count)
    if not 0 <= scan_interval <= 9:
        raise ValueError(f"scan interval must be 0..9, got {scan_interval}")
    if not 0 <= num_scans <= 99:
        raise ValueError(f"number of scans must be 0..99, got {num_scans}")
    params = f"{start_step:04d}{end_step:04d}{cluster_count:02d}{scan_interval:01d}{num_scans:02d}"
    return build_command(_scan_code("M", encoding_chars), params, tag)


def build_gd(
    *,
    start_step: int,
    end_step: int,
    cluster_count: int = 1,
    tag: str = "",
    encoding_chars: int = 3,
) -> bytes:
    """``GD`` (3-char) or ``GS`` (2-char): one scan of the latest measurement (laser must be on)."""
    _check_steps(start_step, end_step, cluster_count)
    params = f"{start_step:04d}{end_step:04d}{cluster_count:02d}"
    return build_command(_scan_code("G", encoding_chars), params, tag)


# --------------------------------------------------------------------------- status codes


def status_meaning(command: str, status: str) -> str:
    """What a two-character status means in reply to ``command`` (e.g. ``"MD"``, ``"04"``)."""
    specific = _COMMAND_STATUS.get(command, {})
    if status in specific:
        return specific[status]
    if status in _COMMON_STATUS:
        return _COMMON_STATUS[status]
    if command in _SCAN_COMMANDS and status.isdigit():
        number = int(status)
        if 21 <= number <= 49:
            return "processing stopped to verify an error"
        if 50 <= number <= 97:
            return "hardware trouble (laser or motor malfunction)"
    return "unknown status"


def status_is_ok(command: str, status: str) -> bool:
    """True if ``status`` is a success for ``command``.

    ``00`` always is; ``99`` is a scan of a continuous ``MD``/``MS`` stream; ``02`` to ``BM``
    means the laser was already on, which is what the caller wanted.
    """
    if status == "00":
        return True
    if status == "99":
        return command in ("MD", "MS")
    return command == "BM" and status == "02"


# --------------------------------------------------------------------------- replies


@dataclass(frozen=True, slots=True)
class Reply:
    """One reply with every checksum verified and stripped.

    Attributes:
        echo: the command line as echoed by the sensor, without its LF (``b"MD0044072501000"``).
        command: the two-letter code at the start of the echo.
        status: the two status characters (``"00"``, ``"99"``, ``"0E"``, ...).
        lines: payload lines without checksum (info lines without their ``;``).
    """

    echo: bytes
    command: str
    status: str
    lines: tuple[bytes, ...]


def find_reply_end(buffer: bytes | bytearray, start: int = 0) -> int:
    """Index just past the blank line ending the first reply at or after ``start``; -1 if none.

    A stream reader frames replies with this: everything up to the returned index is one reply
    (or garbage, which :func:`parse_reply` rejects), and the next reply starts there.
    """
    index = buffer.find(b"\n\n", start)
    return -1 if index < 0 else index + 2


def _strip_checked(line: bytes, *, info: bool) -> bytes:
    if len(line) < 2:
        raise DecodeError("SCIP payload line without data and checksum", reason="truncated")
    data, check = line[:-1], line[-1]
    if info:
        if not data.endswith(b";"):
            raise DecodeError("SCIP information line without ';' separator", reason="malformed")
        data = data[:-1]
    if checksum(data) != check:
        raise DecodeError(f"SCIP line checksum mismatch on {line[:16]!r}", reason="checksum")
    return data


def parse_reply(raw: bytes | bytearray) -> Reply:
    """Parse one complete reply (echo, status, payload lines, blank line) and verify checksums.

    Raises:
        DecodeError: reason ``truncated`` (no terminating blank line, missing status),
            ``malformed`` (bad echo or status, non-ASCII, blank line inside) or ``checksum``.
    """
    raw = bytes(raw)
    if not raw.endswith(b"\n\n"):
        raise DecodeError("SCIP reply does not end with a blank line", reason="truncated")
    parts = raw[:-2].split(b"\n")
    if len(parts) < 2:
        raise DecodeError("SCIP reply without a status line", reason="truncated")
    echo, status_line, payload = parts[0], parts[1], parts[2:]
    if len(echo) < 2 or not echo[:2].isalpha() or not echo[:2].isupper() or not echo.isascii():
        raise DecodeError(f"SCIP reply has no command echo: {echo[:16]!r}", reason="malformed")
    if len(status_line) != 3 or not status_line.isascii() or not status_line[:2].isalnum():
        raise DecodeError(f"SCIP status line malformed: {status_line[:16]!r}", reason="malformed")
    if checksum(status_line[:2]) != status_line[2]:
        raise DecodeError(f"SCIP status checksum mismatch: {status_line!r}", reason="checksum")
    command = echo[:2].decode("ascii")
    info = command in INFO_COMMANDS
    lines = tuple(_strip_checked(line, info=info) for line in payload)
    return Reply(echo=echo, command=command, status=status_line[:2].decode("ascii"), lines=lines)


def encode_reply(
    echo: bytes, status: str, lines: Sequence[bytes] = (), *, info: bool = False
) -> bytes:
    """Build a reply: echo, status with checksum, each payload line with checksum, blank line.

    With ``info`` the lines get the ``;`` separator before their checksum (VV/PP/II replies).
    """
    if len(status) != 2 or not status.isascii():
        raise ValueError(f"SCIP status must be two ASCII characters, got {status!r}")
    status_raw = status.encode("ascii")
    out = [echo, b"\n", status_raw, bytes((checksum(status_raw),)), b"\n"]
    for line in lines:
        out.append(line + b";" if info else line)
        out.append(bytes((checksum(line),)))
        out.append(b"\n")
    out.append(b"\n")
    return b"".join(out)


def encode_info_reply(echo: bytes, status: str, items: Sequence[tuple[str, str]]) -> bytes:
    """Build a VV/PP/II reply from ``(key, value)`` pairs (``KEY:value;<checksum>`` lines)."""
    lines = [f"{key}:{value}".encode("ascii") for key, value in items]
    return encode_reply(echo, status, lines, info=True)


def decode_info(reply: Reply) -> dict[str, str]:
    """The ``KEY: value`` pairs of a successful VV/PP/II reply, in order.

    Raises:
        DecodeError: not an information reply, status not ``00`` (reason ``status``), or a
            line without ``:`` or with non-ASCII text (reason ``malformed``).
    """
    if reply.command not in INFO_COMMANDS:
        raise DecodeError(f"{reply.command} is not an information reply", reason="malformed")
    if reply.status != "00":
        raise DecodeError(
            f"{reply.command} failed: {reply.status} ({status_meaning(reply.command, reply.status)})",
            reason="status",
        )
    items: dict[str, str] = {}
    for line in reply.lines:
        key, sep, value = line.partition(b":")
        if not sep or not key or not line.isascii():
            raise DecodeError(f"SCIP information line malformed: {line[:24]!r}", reason="malformed")
        items[key.decode("ascii")] = value.decode("ascii")
    return items


# --------------------------------------------------------------------------- scans


@dataclass(frozen=True, slots=True)
class ScanReply:
    """One decoded scan reply (``MD``/``MS`` status ``99``, or ``GD``/``GS`` status ``00``).

    Attributes:
        command: ``"MD"``, ``"MS"``, ``"GD"`` or ``"GS"``.
        start_step, end_step, cluster_count: the measured steps as echoed.
        scan_interval, remaining_scans: from an ``MD``/``MS`` echo; ``None`` for ``GD``/``GS``.
        tag: the echoed string tag.
        timestamp_ms: the sensor's 24-bit millisecond timer at the scan's first step.
        ranges_mm: one reading per (clustered) step; values < 20 are error codes (no return).
    """

    command: str
    start_step: int
    end_step: int
    cluster_count: int
    scan_interval: int | None
    remaining_scans: int | None
    tag: str
    timestamp_ms: int
    ranges_mm: tuple[int, ...]


def expected_value_count(start_step: int, end_step: int, cluster_count: int) -> int:
    """Number of readings a scan of ``start_step..end_step`` with ``cluster_count`` carries."""
    return math.ceil((end_step - start_step + 1) / max(cluster_count, 1))


def _digits(field: bytes, name: str) -> int:
    if not field.isdigit():
        raise DecodeError(f"scan echo field {name} is not numeric: {field!r}", reason="malformed")
    return int(field)


def decode_scan(reply: Reply) -> ScanReply:
    """Decode the measurements of a scan reply.

    Raises:
        DecodeError: reason ``status`` if the reply carries no scan (e.g. the ``00`` that
            acknowledges an ``MD``, or an error status), ``malformed`` for a bad echo, data line
            or character, ``truncated`` if data or time stamp are missing or of the wrong length.
    """
    command = reply.command
    if command not in _SCAN_COMMANDS:
        raise DecodeError(f"{command} is not a scan reply", reason="malformed")
    continuous = command[0] == "M"
    data_status = "99" if continuous else "00"
    if reply.status != data_status:
        raise DecodeError(
            f"{command} reply without scan: {reply.status} ({status_meaning(command, reply.status)})",
            reason="status",
        )
    echo = reply.echo
    fixed = _MD_ECHO_CHARS if continuous else _GD_ECHO_CHARS
    if len(echo) < fixed:
        raise DecodeError(f"scan echo too short: {echo!r}", reason="truncated")
    start_step = _digits(echo[2:6], "start step")
    end_step = _digits(echo[6:10], "end step")
    cluster_count = _digits(echo[10:12], "cluster count")
    scan_interval = _digits(echo[12:13], "scan interval") if continuous else None
    remaining = _digits(echo[13:15], "remaining scans") if continuous else None
    if end_step < start_step:
        raise DecodeError(f"scan echo end step {end_step} < start {start_step}", reason="malformed")
    if not reply.lines:
        raise DecodeError("scan reply without time stamp", reason="truncated")
    timestamp_ms = decode_timestamp(reply.lines[0])
    data_lines = reply.lines[1:]
    for line in data_lines[:-1]:
        if len(line) != DATA_LINE_CHARS:
            raise DecodeError(
                f"scan data line of {len(line)} characters before the last", reason="malformed"
            )
    if data_lines and len(data_lines[-1]) > DATA_LINE_CHARS:
        raise DecodeError("scan data line longer than 64 characters", reason="malformed")
    width = 3 if command[1] == "D" else 2
    ranges = _decode_block(b"".join(data_lines), width)
    expected = expected_value_count(start_step, end_step, cluster_count)
    if len(ranges) != expected:
        raise DecodeError(
            f"scan has {len(ranges)} readings, echo announces {expected}", reason="truncated"
        )
    return ScanReply(
        command=command,
        start_step=start_step,
        end_step=end_step,
        cluster_count=cluster_count,
        scan_interval=scan_interval,
        remaining_scans=remaining,
        tag=echo[fixed:].decode("ascii"),
        timestamp_ms=timestamp_ms,
        ranges_mm=ranges,
    )


def encode_scan_reply(
    echo: bytes,
    status: str,
    timestamp_ms: int,
    ranges_mm: Sequence[int],
    *,
    encoding_chars: int = 3,
) -> bytes:
    """Build a scan reply: time stamp line, then readings cut into 64-character lines."""
    block = encode_values(ranges_mm, encoding_chars)
    lines = [encode_timestamp(timestamp_ms)]
    lines.extend(block[i : i + DATA_LINE_CHARS] for i in range(0, len(block), DATA_LINE_CHARS))
    return encode_reply(echo, status, lines)


# --------------------------------------------------------------------------- parameters


@dataclass(frozen=True, slots=True)
class SensorParameters:
    """The ``PP`` reply: what the sensor measures and how its steps map to angles.

    Steps count counter-clockwise seen from above; ``front_step`` looks straight ahead.
    """

    model: str
    min_range_mm: int
    max_range_mm: int
    steps_per_turn: int
    first_step: int
    last_step: int
    front_step: int
    motor_rpm: int

    @property
    def angle_increment_rad(self) -> float:
        """Angle between two adjacent steps (rad)."""
        return 2.0 * math.pi / self.steps_per_turn

    def step_angle_rad(self, step: float) -> float:
        """Beam angle of ``step`` (rad, 0 ahead, positive to the left)."""
        return (step - self.front_step) * self.angle_increment_rad

    @property
    def scan_period_s(self) -> float:
        """Time of one turn of the mirror, i.e. one scan (s)."""
        return 60.0 / self.motor_rpm


#: The URG-04LX as documented: 20 mm..5.6 m, 1024 steps a turn, steps 44..725, 600 rpm.
DEFAULT_PARAMETERS = SensorParameters(
    model="URG-04LX(Hokuyo Automatic Co.,Ltd.)",
    min_range_mm=20,
    max_range_mm=5600,
    steps_per_turn=1024,
    first_step=44,
    last_step=725,
    front_step=384,
    motor_rpm=600,
)

_PP_KEYS = ("DMIN", "DMAX", "ARES", "AMIN", "AMAX", "AFRT", "SCAN")


def decode_parameters(info: dict[str, str]) -> SensorParameters:
    """Turn the pairs of a ``PP`` reply (see :func:`decode_info`) into :class:`SensorParameters`.

    Raises:
        DecodeError: a key is missing (reason ``truncated``), a value is not an integer or the
            values are inconsistent (reason ``malformed``).
    """
    values: dict[str, int] = {}
    for key in _PP_KEYS:
        if key not in info:
            raise DecodeError(f"PP reply lacks {key}", reason="truncated")
        text = info[key].strip()
        if not text.isdigit():
            raise DecodeError(f"PP {key} is not an integer: {text!r}", reason="malformed")
        values[key] = int(text)
    params = SensorParameters(
        model=info.get("MODL", ""),
        min_range_mm=values["DMIN"],
        max_range_mm=values["DMAX"],
        steps_per_turn=values["ARES"],
        first_step=values["AMIN"],
        last_step=values["AMAX"],
        front_step=values["AFRT"],
        motor_rpm=values["SCAN"],
    )
    consistent = (
        params.steps_per_turn > 0
        and params.motor_rpm > 0
        and params.first_step <= params.front_step <= params.last_step
        and params.min_range_mm < params.max_range_mm
    )
    if not consistent:
        raise DecodeError(f"PP values are inconsistent: {values}", reason="malformed")
    return params


def encode_parameters(params: SensorParameters) -> list[tuple[str, str]]:
    """The ``(key, value)`` pairs of a ``PP`` reply describing ``params``."""
    return [
        ("MODL", params.model),
        ("DMIN", str(params.min_range_mm)),
        ("DMAX", str(params.max_range_mm)),
        ("ARES", str(params.steps_per_turn)),
        ("AMIN", str(params.first_step)),
        ("AMAX", str(params.last_step)),
        ("AFRT", str(params.front_step)),
        ("SCAN", str(params.motor_rpm)),
    ]
