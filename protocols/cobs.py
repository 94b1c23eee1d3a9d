"""Consistent Overhead Byte Stuffing (COBS), the byte framing of the Arduino serial link.

Pure data, no I/O. An encoded block holds no 0x00, so a 0x00 delimits frames on the wire
(``protocols/arduino_link.py``, ``docs/arduino-link.md``; the firmware's ``link.c`` does the
same). Its own module since the link codec grew past 600 lines: the framing is a seam of its
own, used by the frame codec and by the tests' firmware scripts.
"""

from __future__ import annotations

from protocols.errors import DecodeError

__all__ = ["cobs_decode", "cobs_decode_short", "cobs_encode"]

_SHORT_BYTES = 254
"""Inputs up to this long cannot hold a complete 255-code block (it spans 255 bytes)."""


def cobs_encode(data: bytes | bytearray) -> bytes:
    """Consistent Overhead Byte Stuffing: the result holds no 0x00 (delimiter not added)."""
    out = bytearray()
    # Each run between zeros becomes one block (runs of 254+ bytes: 255-code blocks first).
    for run in bytes(data).split(b"\x00"):
        while len(run) >= 254:
            out.append(255)
            out += run[:254]
            run = run[254:]
        out.append(len(run) + 1)
        out += run
    return bytes(out)


def cobs_decode(data: bytes | bytearray) -> bytes:
    """Invert :func:`cobs_encode` (input without the 0x00 delimiter).

    Raises:
        DecodeError: reason ``"cobs"`` if a code byte is zero or points past the end.
    """
    if len(data) <= _SHORT_BYTES:
        return bytes(cobs_decode_short(data))
    return bytes(_decode_blocks(data))


def cobs_decode_short(data: bytes | bytearray) -> bytearray:
    """:func:`cobs_decode` of at most 254 bytes (a link frame is at most 33), into a new
    bytearray, walking the code bytes only: every code byte but the first stands where the
    decoded data has a zero, so each is overwritten with 0 and the first dropped. (A 255
    block, the one that adds no zero, is 254 bytes long after its code: in an input this
    short it runs past the end, an error either way.)

    Raises:
        DecodeError: reason ``"cobs"``, as :func:`cobs_decode`.
    """
    if 0 in data:
        raise DecodeError("zero byte inside a COBS frame", reason="cobs")
    out = bytearray(data)
    n = len(out)
    i = 0
    code = 0
    while i < n:
        code = out[i]
        out[i] = 0
        i += code
    if i > n:
        raise DecodeError(f"COBS block of {code} runs past the frame end", reason="cobs")
    del out[:1]
    return out


def _decode_blocks(data: bytes | bytearray) -> bytearray:
    """:func:`cobs_decode` of any length, block by block."""
    out = bytearray()
    i = 0
    n = len(data)
    while i < n:
        code = data[i]
        if code == 0:
            raise DecodeError("zero byte inside a COBS frame", reason="cobs")
        end = i + code
        if end > n:
            raise DecodeError(f"COBS block of {code} runs past the frame end", reason="cobs")
        block = data[i + 1 : end]
        if 0 in block:
            raise DecodeError("zero byte inside a COBS frame", reason="cobs")
        out += block
        i = end
        if code != 255 and i < n:
            out.append(0)
    return out
