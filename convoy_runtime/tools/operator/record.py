"""``convoy record``: every key of a fleet into an MCAP file, payload bytes unchanged.

Layout of a recording (any MCAP tool opens it; ``convoy replay`` and ``convoy report`` read it):

- **One channel per key** (``topic`` = the full key, e.g. ``convoy/@v1/demo/r1/pose``), with
  metadata ``kind`` (the payload kind of ``protocols.keys``) and ``fleet``.
- **Schemas per payload kind.** JSON payloads: schema name ``convoy.v1.<Model>``, encoding
  ``jsonschema``, data = the pydantic model's ``model_json_schema()``; message encoding
  ``json``. Binary payloads (``scan``, ``map``, ``camera``): schema name
  ``convoy.v1.LaserScan`` / ``convoy.v1.OccupancyGrid`` / ``convoy.v1.CameraFrame``, schema
  encoding :data:`BINARY_ENCODING`, data = the byte layout
  of ``protocols/codec.py`` as text; message encoding :data:`BINARY_ENCODING`.
- **Presence** (liveliness tokens ``*/alive``) on channels of the token's key with message
  encoding :data:`PRESENCE_ENCODING` and no schema: data ``b"+"`` when a token appears,
  ``b"-"`` when it goes; replay re-declares the tokens so presence-driven tools work on it.
- Keys outside the protocol are recorded on schemaless channels (message encoding
  ``application/octet-stream``) and counted as ``foreign``.
- **Times.** ``log_time`` = receive time (this machine's wall clock, ns); ``publish_time`` =
  the sender's ``stamp_ns`` read from the payload header (``log_time`` if it has none);
  ``sequence`` = the payload's ``seq``.
"""

from __future__ import annotations

import json
import re
import struct
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from convoy_runtime.engine.bus import Bus, Subscription
from convoy_runtime.tools.operator import RecordingError
from protocols.errors import KeySpaceError
from protocols.keys import fleet_wildcard, parse_key
from protocols.messages import MESSAGE_BY_KIND

SCHEMA_PREFIX = "convoy.v1."
"""Schema names are ``convoy.v1.<Model class name>``."""
BINARY_ENCODING = "convoy-binary-v1"
"""Schema and message encoding of the compact binary payloads (``protocols/codec.py``)."""
PRESENCE_ENCODING = "convoy-presence"
"""Message encoding of presence channels: ``b"+"`` token appeared, ``b"-"`` token gone."""
FOREIGN_ENCODING = "application/octet-stream"
"""Message encoding of keys outside the protocol."""

_BINARY_LAYOUT = {
    "scan": (
        "convoy binary LaserScan, little-endian: magic 'CV' (2), body kind 1 (u8), "
        "schema_version (u8), stamp_ns (u64), seq (u32), sender length n (u8) + n bytes UTF-8; "
        "angle_min_rad, angle_increment_rad, range_min_m, range_max_m, scan_time_s (5 x f32); "
        "odom_pose x_m, y_m, yaw_rad (3 x f32); beam count N (u16); N ranges in millimetres "
        "(u16, 0 = no return). Spec: protocols/README.md, 'Encodings'."
    ),
    "map": (
        "convoy binary OccupancyGrid, little-endian: magic 'CV' (2), body kind 2 (u8), "
        "schema_version (u8), stamp_ns (u64), seq (u32), sender length n (u8) + n bytes UTF-8; "
        "resolution_m (f32); width, height (u16 each); origin_x_m, origin_y_m (f64); zlib "
        "stream of width*height int8 cells (-1 unknown, 0..100), row-major from the origin. "
        "Spec: protocols/README.md, 'Encodings'."
    ),
    "camera": (
        "convoy binary CameraFrame, little-endian: magic 'CV' (2), body kind 3 (u8), "
        "schema_version (u8), stamp_ns (u64), seq (u32), sender length n (u8) + n bytes UTF-8; "
        "image format (u8, 1 = jpeg); width, height in pixels (u16 each); image length N "
        "(u32, <= 524288); N bytes: the JPEG stream, unchanged. "
        "Spec: protocols/README.md, 'Encodings'."
    ),
}

_STAMP_RE = re.compile(rb'"stamp_ns":\s*(\d+)')
_SEQ_RE = re.compile(rb'"seq":\s*(\d+)')
_BIN_HEAD = struct.Struct("<2sBBQIB")
_HEADER_SPAN = 160
"""The header fields come first in every JSON payload (model field order), so a short prefix
holds them; a full parse is the fallback."""


def payload_kind(key: str) -> str | None:
    """The payload kind of a protocol key (``"pose"``, ``"scan"``, ...), or ``None`` if the key
    is outside the protocol or carries no payload (liveliness, queryable)."""
    try:
        kind = parse_key(key).spec.payload
    except (KeySpaceError, KeyError):
        return None
    return kind if kind in MESSAGE_BY_KIND else None


def sender_header(payload: bytes, kind: str | None) -> tuple[int | None, int]:
    """``(stamp_ns, seq)`` of a payload's header without decoding all of it.

    ``stamp_ns`` is ``None`` when the payload has no readable header (foreign or malformed).
    """
    if kind is not None and MESSAGE_BY_KIND[kind].ENCODING == "binary":
        if len(payload) >= _BIN_HEAD.size and payload[:2] == b"CV":
            _, _, _, stamp_ns, seq, _ = _BIN_HEAD.unpack_from(payload)
            return int(stamp_ns), int(seq)
        return None, 0
    head = payload[:_HEADER_SPAN]
    stamp = _STAMP_RE.search(head)
    seq = _SEQ_RE.search(head)
    if stamp is not None:
        return int(stamp.group(1)), int(seq.group(1)) if seq is not None else 0
    try:
        data = json.loads(payload)
        return int(data["stamp_ns"]), int(data.get("seq", 0))
    except (ValueError, TypeError, KeyError, AttributeError):
        return None, 0


def _schema_for(kind: str) -> tuple[str, str, bytes]:
    model = MESSAGE_BY_KIND[kind]
    name = SCHEMA_PREFIX + model.__name__
    if model.ENCODING == "binary":
        return name, BINARY_ENCODING, _BINARY_LAYOUT[kind].encode()
    return name, "jsonschema", json.dumps(model.model_json_schema()).encode()


@dataclass
class RecordStats:
    """What a recorder wrote."""

    messages: int = 0
    bytes: int = 0
    channels: int = 0
    presence_events: int = 0
    foreign: int = 0
    """Messages on keys outside the protocol."""
    unstamped: int = 0
    """Messages whose sender stamp could not be read (publish time = log time)."""
    first_ns: int | None = None
    last_ns: int | None = None
    per_kind: dict[str, int] = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        """Log time between the first and the last message."""
        if self.first_ns is None or self.last_ns is None:
            return 0.0
        return (self.last_ns - self.first_ns) * 1e-9


class McapRecorder:
    """Writes raw fleet traffic into an MCAP file; thread-safe (transport threads call it).

    Args:
        output: the file to create (or an open binary file).
        fleet: recorded in the file's metadata and on every channel.
    """

    def __init__(self, output: Path | IO[bytes], *, fleet: str) -> None:
        from mcap.writer import Writer

        self.fleet = fleet
        self._own_file: IO[bytes] | None = None
        if isinstance(output, Path):
            try:
                self._own_file = output.open("wb")
            except OSError as exc:
                raise RecordingError(f"cannot create {output}: {exc.strerror}") from None
            stream: IO[bytes] = self._own_file
        else:
            stream = output
        self._writer = Writer(stream)
        self._writer.start(profile="", library="convoy-runtime")
        self._writer.add_metadata("convoy", {"fleet": fleet, "format": "convoy-mcap-v1"})
        self._lock = threading.Lock()
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self._closed = False
        self.stats = RecordStats()

    def _channel(self, key: str, encoding: str, kind: str | None) -> int:
        found = self._channels.get((key, encoding))
        if found is not None:
            return found
        schema_id = 0
        if kind is not None:
            schema_id = self._schemas.get(kind, 0)
            if not schema_id:
                name, schema_encoding, data = _schema_for(kind)
                schema_id = self._writer.register_schema(name, schema_encoding, data)
                self._schemas[kind] = schema_id
        meta = {"fleet": self.fleet, "kind": kind or ("presence" if encoding ==
                                                       PRESENCE_ENCODING else "foreign")}
        channel_id = self._writer.register_channel(key, encoding, schema_id, meta)
        self._channels[(key, encoding)] = channel_id
        self.stats.channels += 1
        return channel_id

    def _note(self, recv_ns: int, size: int) -> None:
        s = self.stats
        s.messages += 1
        s.bytes += size
        s.first_ns = recv_ns if s.first_ns is None else min(s.first_ns, recv_ns)
        s.last_ns = recv_ns if s.last_ns is None else max(s.last_ns, recv_ns)

    def add(self, key: str, payload: bytes, recv_ns: int) -> None:
        """Record one payload received on ``key`` at ``recv_ns`` (wall clock, ns)."""
        kind = payload_kind(key)
        if kind is None:
            encoding = FOREIGN_ENCODING
        else:
            encoding = "json" if MESSAGE_BY_KIND[kind].ENCODING == "json" else BINARY_ENCODING
        stamp_ns, seq = sender_header(payload, kind)
        with self._lock:
            if self._closed:
                return
            channel_id = self._channel(key, encoding, kind)
            if kind is None:
                self.stats.foreign += 1
            else:
                self.stats.per_kind[kind] = self.stats.per_kind.get(kind, 0) + 1
            if stamp_ns is None:
                self.stats.unstamped += 1
            self._writer.add_message(channel_id, log_time=recv_ns, data=payload,
                                     publish_time=stamp_ns if stamp_ns is not None else recv_ns,
                                     sequence=seq)
            self._note(recv_ns, len(payload))

    def add_presence(self, key: str, alive: bool, recv_ns: int) -> None:
        """Record a liveliness token appearing (``alive``) or going on ``key``."""
        with self._lock:
            if self._closed:
                return
            channel_id = self._channel(key, PRESENCE_ENCODING, None)
            self._writer.add_message(channel_id, log_time=recv_ns, data=b"+" if alive else b"-",
                                     publish_time=recv_ns)
            self.stats.presence_events += 1

    def close(self) -> RecordStats:
        """Write the summary and close the file (idempotent); returns the stats."""
        with self._lock:
            if not self._closed:
                self._closed = True
                self._writer.finish()
                if self._own_file is not None:
                    self._own_file.close()
        return self.stats


def attach(bus: Bus, recorder: McapRecorder, fleet: str) -> list[Subscription]:
    """Feed ``recorder`` with every sample and presence change of ``fleet`` on ``bus``.

    Raw samples are taken below the typed layer, so the file holds the exact wire bytes (and
    malformed payloads too: a recording is evidence).
    """
    expr = fleet_wildcard(fleet)

    def on_sample(key: str, payload: bytes) -> None:
        recorder.add(key, payload, time.time_ns())

    def on_presence(key: str, alive: bool) -> None:
        recorder.add_presence(key, alive, time.time_ns())

    # The Bus interface has no public raw subscription; the recorder is the one client that
    # needs the undecoded bytes.
    return [bus.subscribe_raw(expr, on_sample),
            bus.watch_presence(expr, on_presence, history=True)]


def record(
    bus: Bus,
    path: Path,
    *,
    fleet: str,
    stop: threading.Event,
    duration_s: float | None = None,
    on_tick: Callable[[float, RecordStats], None] | None = None,
    tick_s: float = 0.25,
) -> RecordStats:
    """Record ``fleet`` from ``bus`` into ``path`` until ``stop`` is set or ``duration_s`` passes.

    The file is always finished (summary and index written) before this returns, also when
    ``stop`` comes from Ctrl-C. ``on_tick(elapsed_s, stats)`` is called every ``tick_s``.
    """
    recorder = McapRecorder(path, fleet=fleet)
    subs: list[Subscription] = []
    started = time.monotonic()
    try:
        subs = attach(bus, recorder, fleet)
        while not stop.is_set():
            elapsed = time.monotonic() - started
            if on_tick is not None:
                on_tick(elapsed, recorder.stats)
            if duration_s is not None and elapsed >= duration_s:
                break
            wait = tick_s if duration_s is None else min(tick_s, max(0.0, duration_s - elapsed))
            stop.wait(wait)
    finally:
        for sub in subs:
            sub.close()
        stats = recorder.close()
    return stats


# -- reading ----------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RecordedMessage:
    """One message of a recording. ``kind`` is a payload kind, ``"presence"`` or ``None``."""

    key: str
    payload: bytes
    log_time_ns: int
    publish_time_ns: int
    kind: str | None
    encoding: str


@dataclass(frozen=True)
class RecordingInfo:
    """A recording's summary: time span, message count and the channels by key."""

    path: Path
    start_ns: int
    end_ns: int
    messages: int
    channels: dict[str, str]
    """Key → message encoding."""
    fleet: str | None

    @property
    def duration_s(self) -> float:
        """Log time from the first to the last message."""
        return (self.end_ns - self.start_ns) * 1e-9


def _open(path: Path) -> IO[bytes]:
    try:
        return path.open("rb")
    except FileNotFoundError:
        raise RecordingError(f"recording {path} does not exist") from None
    except OSError as exc:
        raise RecordingError(f"recording {path} cannot be read: {exc.strerror}") from None


def read_recording(path: Path) -> Iterator[RecordedMessage]:
    """Every message of the recording at ``path``, in log-time order.

    Raises:
        RecordingError: the file is missing or not a readable MCAP file.
    """
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    with _open(path) as stream:
        try:
            reader = make_reader(stream)
            for _schema, channel, message in reader.iter_messages(log_time_order=True):
                kind = channel.metadata.get("kind")
                yield RecordedMessage(
                    key=channel.topic, payload=bytes(message.data),
                    log_time_ns=message.log_time, publish_time_ns=message.publish_time,
                    kind=None if kind == "foreign" else kind,
                    encoding=channel.message_encoding,
                )
        except (McapError, struct.error, ValueError, EOFError) as exc:
            raise RecordingError(f"{path} is not a readable MCAP recording: {exc}") from None


def recording_info(path: Path) -> RecordingInfo:
    """The summary of the recording at ``path`` (from its summary section if present).

    Raises:
        RecordingError: the file is missing, not MCAP, or holds no message.
    """
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    with _open(path) as stream:
        try:
            reader = make_reader(stream)
            summary = reader.get_summary()
            fleet = None
            for meta in reader.iter_metadata():
                if meta.name == "convoy":
                    fleet = meta.metadata.get("fleet")
        except (McapError, struct.error, ValueError, EOFError) as exc:
            raise RecordingError(f"{path} is not a readable MCAP recording: {exc}") from None
    if summary is None or summary.statistics is None:
        # An unfinished file (the recorder was killed): scan it instead.
        msgs = list(read_recording(path))
        if not msgs:
            raise RecordingError(f"{path} holds no message")
        return RecordingInfo(path, msgs[0].log_time_ns, msgs[-1].log_time_ns, len(msgs),
                             {m.key: m.encoding for m in msgs}, fleet)
    stats: Any = summary.statistics
    if stats.message_count == 0:
        raise RecordingError(f"{path} holds no message")
    channels = {c.topic: c.message_encoding for c in summary.channels.values()}
    return RecordingInfo(path, stats.message_start_time, stats.message_end_time,
                         stats.message_count, channels, fleet)


def format_bytes(n: int) -> str:
    """``1234567`` → ``"1.2 MB"``."""
    size = float(n)
    for unit in ("B", "kB", "MB", "GB"):
        if size < 1000 or unit == "GB":
            return f"{size:.0f} {unit}" if unit == "B" else f"{size:.1f} {unit}"
        size /= 1000
    return f"{size:.1f} GB"
