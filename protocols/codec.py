"""Wire codecs: JSON for small messages, a compact binary form for scans, grids and images.

JSON payloads are the model's JSON (UTF-8), readable by any Zenoh tool.

Binary payloads (``LaserScan``, ``OccupancyGrid``, ``CameraFrame``) are little-endian::

    offset size  field
    0      2     magic b"CV"
    2      1     body kind: 1 = LaserScan, 2 = OccupancyGrid, 3 = CameraFrame
    3      1     schema_version (1)
    4      8     stamp_ns   u64
    12     4     seq        u32
    16     8     session    u64
    24     1     sender length n (0..64), then n bytes UTF-8

    LaserScan body (after the sender):
           4×5   angle_min_rad, angle_increment_rad, range_min_m, range_max_m, scan_time_s  f32
           4×3   odom_pose x_m, y_m, yaw_rad  f32
           2     beam count N  u16 (≤ 4096)
           2×N   ranges in millimetres u16 (0 = no return; ranges are rounded to 1 mm and
                 clipped to 65.535 m)

    OccupancyGrid body:
           4     resolution_m f32
           2+2   width, height u16
           8+8   origin_x_m, origin_y_m f64
           rest  zlib-compressed cells, width*height signed bytes (-1 unknown, 0..100)

    CameraFrame body:
           1     image format u8: 1 = jpeg
           2+2   width, height u16 (pixels, 1..8192)
           4     image length N u32 (≤ 512 KiB, MAX_IMAGE_BYTES)
           N     the JPEG stream, unchanged (starts with the SOI marker ff d8)

A 682-beam scan is 1,423 bytes plus the sender id. Every decoding failure — malformed,
truncated, oversized, wrong magic or wrong schema version — raises
:class:`protocols.errors.DecodeError` with a ``reason``; nothing else escapes.
"""

from __future__ import annotations

import functools
import re
import struct
import typing
import zlib
from collections.abc import Callable
from functools import partial
from typing import TypeVar

from pydantic import BaseModel, ValidationError

from protocols.errors import DecodeError, ProtocolError
from protocols.messages import (
    MAX_IMAGE_BYTES,
    MESSAGE_TYPES,
    SCHEMA_VERSION,
    CameraFrame,
    LaserScan,
    Message,
    OccupancyGrid,
    Pose2D,
)

M = TypeVar("M", bound=Message)

MAX_JSON_BYTES = 1 << 20
"""Largest JSON payload accepted (1 MiB): a path of 10,000 poses fits, a flood does not."""
MAX_BINARY_BYTES = 16 << 20
"""Largest binary payload accepted (16 MiB, a compressed 8192×8192 grid)."""

_MAGIC = b"CV"
_KIND_SCAN = 1
_KIND_GRID = 2
_KIND_CAMERA = 3
_HEAD = struct.Struct("<2sBBQIQB")
_SCAN = struct.Struct("<8fH")
_GRID = struct.Struct("<fHHdd")
_CAMERA = struct.Struct("<BHHI")
_IMAGE_FORMATS = {"jpeg": 1}
_IMAGE_FORMAT_NAMES = {code: name for name, code in _IMAGE_FORMATS.items()}
_MM = 1000.0


def encode(msg: Message) -> bytes:
    """Encode a message in its wire form (JSON or binary, by its type).

    Raises:
        ProtocolError: a value does not fit its binary field (e.g. an odometry pose beyond
            the 32-bit float range in a scan).
    """
    if msg.ENCODING != "binary":
        # The model's own serializer, called directly: the same bytes as
        # ``model_dump_json()`` without its keyword plumbing or the str → bytes copy (this
        # runs per published message).
        return msg.__pydantic_serializer__.to_json(msg)
    return _encode_binary(msg, msg.stamp_ns, msg.seq, msg.session, msg.sender)


def encode_stamped(msg: Message, *, session: int, seq: int, sender: str) -> bytes:
    """``encode(msg.model_copy(update={"session": session, "seq": seq, "sender": sender}))``,
    without making the copy.

    This is what a publisher sends for every message (the bus stamps the envelope): the body
    is encoded as it is, and the header carries the given ``session``, ``seq`` and ``sender``
    instead of the message's own. The bytes are those of the copy's encoding, exactly.

    Raises:
        ProtocolError: as :func:`encode`.
    """
    if msg.ENCODING == "binary":
        return _encode_binary(msg, msg.stamp_ns, seq, session, sender)
    body = msg.__pydantic_serializer__.to_json(msg)
    # The JSON header is {"schema_version":1,"stamp_ns":N,"seq":N,"sender":"…","session":N,
    # (the base class's fields come first). Only numbers precede "seq", and no JSON string
    # holds a quote that follows a comma unescaped, so the first ,"seq": and the first
    # ,"session": after it are the header's; an int session's digits end at the next comma.
    quoted = _plain_json_string(sender) if type(sender) is str else None
    if (quoted is not None and type(seq) is int and type(session) is int
            and type(msg.session) is int):
        at = body.find(b',"seq":', _STAMP_AT)
        end = body.find(b",", body.find(b',"session":', at) + 11)
        if at > 0 and end > at:
            return b'%s,"seq":%d,"sender":%s,"session":%d%s' % (
                body[:at], seq, quoted, session, body[end:])
    # A sender that needs JSON escapes: the copy, as the serializer writes it.
    return encode(msg.model_copy(update={"session": session, "seq": seq, "sender": sender}))


_STAMP_AT = len(b'{"schema_version":1,"stamp_ns":')
"""Where the digits of ``stamp_ns`` start in a JSON payload."""

_PLAIN_TEXT = re.compile(r"[\x20\x21\x23-\x5b\x5d-\x7e]*")
"""Printable ASCII without ``"`` and ``\\``: written in JSON as it is, with no escape."""


@functools.lru_cache(maxsize=256)
def _plain_json_string(text: str) -> bytes | None:
    """``text`` as a JSON string (quotes included) if it needs no escape, else None."""
    return b'"%s"' % text.encode() if _PLAIN_TEXT.fullmatch(text) else None


def _encode_binary(msg: Message, stamp_ns: int, seq: int, session: int, sender: str) -> bytes:
    head = (stamp_ns, seq, session, sender)
    try:
        if isinstance(msg, LaserScan):
            return _encode_scan(msg, head)
        if isinstance(msg, OccupancyGrid):
            return _encode_grid(msg, head)
        if isinstance(msg, CameraFrame):
            return _encode_camera(msg, head)
    except (struct.error, OverflowError) as exc:
        raise ProtocolError(f"{msg.KIND}: a value does not fit its wire field: {exc}") from None
    raise ProtocolError(f"no binary codec for {type(msg).__name__}")


def decode(data: bytes | bytearray | memoryview, msg_type: type[M]) -> M:
    """Decode ``data`` as a ``msg_type``; raise :class:`DecodeError` on any bad input."""
    try:
        decode_as = _DECODERS[msg_type]
    except KeyError:
        decode_as = _DECODERS.setdefault(msg_type, decoder_for(msg_type))
    return decode_as(data)  # type: ignore[return-value]


def decoder_for(msg_type: type[M]) -> Callable[[bytes | bytearray | memoryview], M]:
    """``lambda data: decode(data, msg_type)``, specialised once for a subscriber.

    Same checks and the same :class:`DecodeError` reasons as :func:`decode` (which keeps one
    of these per type). For a JSON type the returned function calls the model's validator
    with no per-call dispatch on the type: it runs for every sample on the transport's
    thread, where each Python frame costs latency.
    """
    if msg_type.ENCODING == "binary":
        return partial(_decode_binary, msg_type=msg_type)
    kind = msg_type.KIND
    validate_json = msg_type.__pydantic_validator__.validate_json

    def decode_json(data: bytes | bytearray | memoryview) -> M:
        raw = data if type(data) is bytes else bytes(data)
        if len(raw) > MAX_JSON_BYTES:
            raise DecodeError(f"{kind}: {len(raw)} bytes is oversized", reason="oversized")
        try:
            # The model's validator, called directly: ``model_validate_json`` with every
            # option at its default, minus a Python frame.
            return validate_json(raw)
        except ValidationError as exc:
            raise DecodeError(f"{kind}: {_summarise(exc)}", reason=_reason(exc)) from None
        except (ValueError, TypeError, UnicodeDecodeError) as exc:
            raise DecodeError(f"{kind}: {exc}", reason="malformed") from None

    return decode_json


_DECODERS: dict[type[Message], Callable[[bytes | bytearray | memoryview], Message]] = {}
""":func:`decoder_for` of every type :func:`decode` has been asked for."""


def _decode_binary(data: bytes | bytearray | memoryview, *, msg_type: type[M]) -> M:
    raw = bytes(data)
    try:
        if len(raw) > MAX_BINARY_BYTES:
            raise DecodeError(f"{msg_type.KIND}: {len(raw)} bytes is oversized",
                              reason="oversized")
        if msg_type is LaserScan:
            return _decode_scan(raw)  # type: ignore[return-value]
        if msg_type is OccupancyGrid:
            return _decode_grid(raw)  # type: ignore[return-value]
        if msg_type is CameraFrame:
            return _decode_camera(raw)  # type: ignore[return-value]
        raise DecodeError(f"no binary codec for {msg_type.__name__}", reason="malformed")
    except DecodeError:
        raise
    except ValidationError as exc:
        raise DecodeError(f"{msg_type.KIND}: {_summarise(exc)}", reason=_reason(exc)) from None
    except (ValueError, TypeError, struct.error, zlib.error, UnicodeDecodeError,
            OverflowError) as exc:
        raise DecodeError(f"{msg_type.KIND}: {exc}", reason="malformed") from None


_RANGE_ERRORS = frozenset({"greater_than", "greater_than_equal", "less_than", "less_than_equal"})


def _field_names() -> frozenset[str]:
    names: set[str] = set()
    todo: list[type[BaseModel]] = list(MESSAGE_TYPES)
    while todo:
        model = todo.pop()
        for name, info in model.model_fields.items():
            names.add(name)
            for arg in typing.get_args(info.annotation) or (info.annotation,):
                if isinstance(arg, type) and issubclass(arg, BaseModel) and arg not in todo:
                    todo.append(arg)
    return frozenset(names)


_FIELD_NAMES = _field_names()
"""Every field name of every message model (a rejection's label names one, never a value)."""


def _reason(exc: ValidationError) -> str:
    """The rejection counter's label: ``version``, ``malformed``, ``range:<field>`` (a number
    outside its physical range, :mod:`protocols.messages`) or ``invalid``."""
    for err in exc.errors():
        if err.get("loc") and err["loc"][0] == "schema_version":
            return "version"
        if err.get("type") == "json_invalid":
            return "malformed"
    for err in exc.errors():
        if err.get("type") in _RANGE_ERRORS:
            # The innermost field name: a dict key or a tuple index on the path is data.
            field = next((p for p in reversed(err.get("loc", ())) if p in _FIELD_NAMES), "value")
            return f"range:{field}"
    return "invalid"


def _summarise(exc: ValidationError) -> str:
    errors = exc.errors()
    first = errors[0]
    loc = ".".join(str(p) for p in first.get("loc", ())) or "payload"
    more = f" (+{len(errors) - 1} more)" if len(errors) > 1 else ""
    return f"{loc}: {first.get('msg', 'invalid')}{more}"


_Envelope = tuple[int, int, int, str]
"""The header values a binary payload carries: (stamp_ns, seq, session, sender)."""


def _head(kind: int, envelope: _Envelope) -> bytes:
    stamp_ns, seq, session, sender = envelope
    sender_bytes = sender.encode()
    return _HEAD.pack(_MAGIC, kind, SCHEMA_VERSION, stamp_ns, seq, session,
                      len(sender_bytes)) + sender_bytes


def _read_head(raw: bytes, kind: int) -> tuple[dict[str, object], int]:
    if len(raw) < _HEAD.size:
        raise DecodeError(f"{len(raw)} bytes is shorter than the header", reason="truncated")
    magic, got_kind, version, stamp_ns, seq, session, n = _HEAD.unpack_from(raw)
    if magic != _MAGIC:
        raise DecodeError("bad magic: not a convoy binary payload", reason="malformed")
    if got_kind != kind:
        raise DecodeError(f"body kind {got_kind}, expected {kind}", reason="malformed")
    if version != SCHEMA_VERSION:
        raise DecodeError(f"schema version {version} is not {SCHEMA_VERSION}", reason="version")
    end = _HEAD.size + n
    if len(raw) < end:
        raise DecodeError("truncated sender id", reason="truncated")
    sender = raw[_HEAD.size:end].decode()
    return {"stamp_ns": stamp_ns, "seq": seq, "sender": sender, "session": session}, end


def _encode_scan(msg: LaserScan, envelope: _Envelope) -> bytes:
    ranges = msg.ranges_m
    o = msg.odom_pose
    body = _SCAN.pack(msg.angle_min_rad, msg.angle_increment_rad, msg.range_min_m,
                      msg.range_max_m, msg.scan_time_s, o.x_m, o.y_m, o.yaw_rad, len(ranges))
    u16s = f"<{len(ranges)}H"
    try:
        # Usually every range rounds into 0..65535: round each (``float.__round__`` is
        # ``round`` of a float without its method lookup), without a Python frame per beam,
        # and let ``struct`` refuse a scan where one does not fit.
        millimetres = struct.pack(u16s, *map(float.__round__, map(_MM.__mul__, ranges)))
    except (struct.error, TypeError, ValueError, OverflowError):
        # A range beyond the u16 (clipped), or one that is no float: each beam on its own.
        millimetres = struct.pack(u16s, *[min(65535, max(0, round(r * _MM))) for r in ranges])
    return _head(_KIND_SCAN, envelope) + body + millimetres


def _decode_scan(raw: bytes) -> LaserScan:
    head, offset = _read_head(raw, _KIND_SCAN)
    if len(raw) < offset + _SCAN.size:
        raise DecodeError("truncated scan body", reason="truncated")
    a_min, a_inc, r_min, r_max, t_scan, ox, oy, oyaw, n = _SCAN.unpack_from(raw, offset)
    offset += _SCAN.size
    if n > 4096:
        raise DecodeError(f"{n} beams is oversized (max 4096)", reason="oversized")
    if len(raw) != offset + 2 * n:
        reason = "truncated" if len(raw) < offset + 2 * n else "malformed"
        raise DecodeError(f"scan body holds {len(raw) - offset} bytes for {n} beams",
                          reason=reason)
    ranges = tuple(r / _MM for r in struct.unpack_from(f"<{n}H", raw, offset))
    return LaserScan(
        **head,
        angle_min_rad=a_min, angle_increment_rad=a_inc, range_min_m=r_min, range_max_m=r_max,
        scan_time_s=t_scan, ranges_m=ranges, odom_pose=Pose2D(x_m=ox, y_m=oy, yaw_rad=oyaw),
    )


def _encode_grid(msg: OccupancyGrid, envelope: _Envelope) -> bytes:
    body = _GRID.pack(msg.resolution_m, msg.width, msg.height, msg.origin_x_m, msg.origin_y_m)
    return _head(_KIND_GRID, envelope) + body + zlib.compress(msg.cells, 6)


def _decode_grid(raw: bytes) -> OccupancyGrid:
    head, offset = _read_head(raw, _KIND_GRID)
    if len(raw) < offset + _GRID.size:
        raise DecodeError("truncated grid body", reason="truncated")
    res, width, height, ox, oy = _GRID.unpack_from(raw, offset)
    offset += _GRID.size
    expected = width * height
    inflater = zlib.decompressobj()
    # max_length bounds the output, so a compression bomb cannot exhaust memory.
    cells = inflater.decompress(raw[offset:], expected + 1)
    if len(cells) != expected or not inflater.eof:
        raise DecodeError(
            f"grid cells decompress to {len(cells)} bytes, expected {expected}",
            reason="oversized" if len(cells) > expected else "truncated",
        )
    return OccupancyGrid(**head, resolution_m=res, width=width,
                         height=height, origin_x_m=ox, origin_y_m=oy, cells=cells)


def _encode_camera(msg: CameraFrame, envelope: _Envelope) -> bytes:
    body = _CAMERA.pack(_IMAGE_FORMATS[msg.format], msg.width, msg.height, len(msg.data))
    return _head(_KIND_CAMERA, envelope) + body + msg.data


def _decode_camera(raw: bytes) -> CameraFrame:
    head, offset = _read_head(raw, _KIND_CAMERA)
    if len(raw) < offset + _CAMERA.size:
        raise DecodeError("truncated camera body", reason="truncated")
    code, width, height, n = _CAMERA.unpack_from(raw, offset)
    offset += _CAMERA.size
    image_format = _IMAGE_FORMAT_NAMES.get(code)
    if image_format is None:
        raise DecodeError(f"unknown image format {code}", reason="malformed")
    if n > MAX_IMAGE_BYTES:
        raise DecodeError(f"{n} image bytes is oversized (max {MAX_IMAGE_BYTES})",
                          reason="oversized")
    if len(raw) != offset + n:
        reason = "truncated" if len(raw) < offset + n else "malformed"
        raise DecodeError(f"camera body holds {len(raw) - offset} bytes for a {n}-byte image",
                          reason=reason)
    return CameraFrame(**head, format=image_format, width=width, height=height,
                       data=raw[offset:])
