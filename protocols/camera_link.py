"""The byte protocol of a camera that streams JPEG frames over TCP (the world's simulated camera).

One direction, server to client; each frame is::

    4      image length N, u32 big-endian (1..MAX_IMAGE_BYTES)
    N      one complete JPEG stream (starts with the SOI marker ff d8)

Nothing else is on the wire: the server sends a frame at its own rate to every connected
client; a client that reads slower than that finds several frames buffered and keeps the newest
(``robots/camera.py``, ``TcpJpegSource``). :func:`jpeg_size` reads an image's width and height
from its frame header, so a receiver knows them without decoding the picture. Pure data: no
I/O here.
"""

from __future__ import annotations

import struct

from protocols.errors import DecodeError
from protocols.messages import JPEG_SOI, MAX_IMAGE_BYTES

__all__ = ["LENGTH", "MAX_IMAGE_BYTES", "check_length", "frame", "jpeg_size"]

LENGTH = struct.Struct(">I")
"""The length prefix of every frame."""

_SEGMENT = struct.Struct(">BBH")
_SOF_BODY = struct.Struct(">BHH")
# Start-of-frame markers (baseline, progressive, lossless, arithmetic...): every C0..CF but
# DHT (C4), JPG (C8) and DAC (CC), which share the range.
_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
# Markers that stand alone, without a length: TEM, RST0..7, SOI, EOI.
_STANDALONE = frozenset({0x01, *range(0xD0, 0xDA)})


def frame(jpeg: bytes) -> bytes:
    """``jpeg`` with its length prefix, ready to send.

    Raises:
        DecodeError: ``jpeg`` is empty, larger than :data:`MAX_IMAGE_BYTES` or not a JPEG
            stream (reason ``oversized`` / ``malformed``).
    """
    check_length(len(jpeg))
    if not jpeg.startswith(JPEG_SOI):
        raise DecodeError("not a JPEG stream (no start-of-image marker)", reason="malformed")
    return LENGTH.pack(len(jpeg)) + jpeg


def check_length(n: int) -> int:
    """``n`` if it is a valid frame length, else :class:`DecodeError` (a broken stream)."""
    if n == 0:
        raise DecodeError("an empty camera frame", reason="malformed")
    if n > MAX_IMAGE_BYTES:
        raise DecodeError(f"a {n}-byte camera frame is oversized (max {MAX_IMAGE_BYTES})",
                          reason="oversized")
    return n


def jpeg_size(jpeg: bytes) -> tuple[int, int]:
    """``(width, height)`` in pixels of a JPEG stream, read from its start-of-frame segment.

    Raises:
        DecodeError: not a JPEG stream, or it ends before a start-of-frame segment.
    """
    if not jpeg.startswith(JPEG_SOI):
        raise DecodeError("not a JPEG stream (no start-of-image marker)", reason="malformed")
    offset = len(JPEG_SOI)
    while offset + _SEGMENT.size <= len(jpeg):
        if jpeg[offset] != 0xFF:
            raise DecodeError(f"no JPEG marker at byte {offset}", reason="malformed")
        marker = jpeg[offset + 1]
        if marker == 0xFF:  # fill byte before a marker
            offset += 1
            continue
        if marker in _STANDALONE:
            offset += 2
            continue
        _, _, length = _SEGMENT.unpack_from(jpeg, offset)
        if length < 2:
            raise DecodeError(f"JPEG segment length {length} at byte {offset}",
                              reason="malformed")
        if marker in _SOF_MARKERS:
            if offset + 4 + _SOF_BODY.size > len(jpeg):
                break
            _, height, width = _SOF_BODY.unpack_from(jpeg, offset + 4)
            if width == 0 or height == 0:
                raise DecodeError(f"JPEG image of {width}x{height} pixels", reason="malformed")
            return width, height
        offset += 2 + length
    raise DecodeError("the JPEG stream ends before its start-of-frame segment",
                      reason="truncated")
