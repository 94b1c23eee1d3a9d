"""A recording (``convoy record``'s MCAP) as a rosbag2 folder that ROS 2 tools open.

The folder holds ``metadata.yaml`` (rosbag2 format version 9, Jazzy's) and one MCAP file whose
channels have message encoding ``cdr`` and ``ros2msg`` schemas (the message definitions of the
chosen distribution's ``common_interfaces``), with each topic's RIHS01 type hash in the
metadata. Topics, frames and stamps: :mod:`convoy_runtime.tools.operator.ros2.convert`. Each
message's bag timestamp is the time the recorder received the payload. The export's provenance
is in the metadata's ``custom_data``: ``convoy.format``, ``convoy.source`` (the recording's file
name), ``convoy.stamps`` and ``convoy.clock_offsets_ns`` (JSON: the offset each source's stamps
were mapped by).

The writer is the ``rosbags`` library's (pure Python): it writes the metadata file, the MCAP
storage and CDR from the same type store that gives the message definitions, so the schemas,
the hashes and the bytes cannot disagree.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final, Literal

from convoy_runtime.tools.operator import RecordingError
from convoy_runtime.tools.operator.record import read_recording, sender_header
from convoy_runtime.tools.operator.ros2.convert import (
    IMAGE_TYPE,
    KINDS,
    MAP_TOPIC,
    SCAN_TYPE,
    TF_TOPIC,
    Ros2Converter,
    RosMessage,
    Stamps,
    clock_source,
)
from convoy_runtime.tools.operator.ros2.convert import typestore_for as typestore_for
from convoy_runtime.tools.operator.ros2.typehash import rihs01
from protocols.errors import KeySpaceError
from protocols.keys import parse_key

BAG_VERSION: Final[Literal[9]] = 9
"""rosbag2 metadata format version written (ROS 2 Jazzy's)."""


@dataclass
class BagStats:
    """What a bag export wrote."""

    path: Path
    messages: int = 0
    per_topic: dict[str, int] = field(default_factory=dict)
    skipped: int = 0
    """Source payloads that could not be decoded."""
    offsets_ns: dict[str, int] = field(default_factory=dict)
    """Per clock source (robot id, else the payload kind): receive − sender stamp, as mapped."""


def source_of(key: str) -> tuple[str, str] | None:
    """``(source, kind)`` of a protocol key the bag uses; the source is whose clock stamps it
    (:func:`~convoy_runtime.tools.operator.ros2.convert.clock_source`)."""
    try:
        parsed = parse_key(key)
        kind = parsed.spec.payload
    except (KeySpaceError, KeyError):
        return None
    if kind not in KINDS:
        return None
    return clock_source(parsed.robot, kind), kind


def clock_offsets(recording: Path) -> dict[str, int]:
    """Each source's smallest ``receive − stamp`` over the whole recording (ns).

    The same estimate as :class:`~convoy_runtime.engine.clock.ClockMap`, over every message instead of
    a sliding window: the sender's clock offset plus the smallest transport latency.
    """
    offsets: dict[str, int] = {}
    for msg in read_recording(recording):
        found = source_of(msg.key)
        if found is None:
            continue
        stamp_ns, _ = sender_header(msg.payload, found[1])
        if stamp_ns is None:
            continue
        delta = msg.log_time_ns - stamp_ns
        if found[0] not in offsets or delta < offsets[found[0]]:
            offsets[found[0]] = delta
    return offsets


def offered_qos(topic: str, msgtype: str) -> Any:
    """The QoS ``ros2 bag play`` republishes ``topic`` with: ``/map`` transient local (depth 1,
    as map_server offers it, so RViz's and Nav2's map subscribers get it), scans and images
    best effort (sensor data), ``/tf`` depth 100, the rest reliable depth 10."""
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    reliability, durability, depth = QosReliability.RELIABLE, QosDurability.VOLATILE, 10
    if topic == MAP_TOPIC:
        durability, depth = QosDurability.TRANSIENT_LOCAL, 1
    elif msgtype in (SCAN_TYPE, IMAGE_TYPE):
        reliability, depth = QosReliability.BEST_EFFORT, 5
    elif topic == TF_TOPIC:
        depth = 100
    default = QosTime(0, 0)
    return Qos(QosHistory.KEEP_LAST, depth, reliability, durability, default, default,
               QosLiveliness.AUTOMATIC, default, False)


class BagWriter:
    """Writes :class:`RosMessage` s into a new rosbag2 folder (MCAP storage, CDR).

    Args:
        out: the folder to create; it must not exist yet.
        typestore: the ``rosbags`` type store the messages come from.
    """

    def __init__(self, out: Path, typestore: Any, *,
                 custom_data: dict[str, str] | None = None) -> None:
        from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

        if out.exists():
            raise RecordingError(f"{out} exists already: a bag is written into a new folder")
        if not out.parent.is_dir():
            raise RecordingError(f"cannot create {out}: {out.parent} is not a folder")
        self._ts = typestore
        self._writer: Writer | None = Writer(out, version=BAG_VERSION,
                                             storage_plugin=StoragePlugin.MCAP)
        # rosbag2 reads custom_data as a map: rosbags writes null for an empty one, which
        # `ros2 bag` cannot convert, so there is always at least the format entry.
        for key, value in {"convoy.format": "convoy-ros2-bag-v1", **(custom_data or {})}.items():
            self._writer.set_custom_data(key, value)
        # zstd-compressed MCAP chunks (the MCAP storage's own compression, which every MCAP
        # reader undoes; the bag's files keep their .mcap name).
        self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self._writer.open()
        self._connections: dict[str, Any] = {}
        self.path = out
        self.per_topic: dict[str, int] = {}

    def write(self, message: RosMessage) -> None:
        """Serialize ``message`` to CDR and add it to its topic."""
        if self._writer is None:
            raise RecordingError(f"the bag {self.path} is closed")
        conn = self._connections.get(message.topic)
        if conn is None:
            conn = self._writer.add_connection(
                message.topic, message.msgtype, typestore=self._ts,
                rihs01=rihs01(self._ts.fielddefs, message.msgtype),
                offered_qos_profiles=[offered_qos(message.topic, message.msgtype)])
            self._connections[message.topic] = conn
        data = self._ts.serialize_cdr(message.msg, message.msgtype)
        self._writer.write(conn, message.log_time_ns, data)
        self.per_topic[message.topic] = self.per_topic.get(message.topic, 0) + 1

    def close(self) -> None:
        """Write the summary and ``metadata.yaml`` (idempotent)."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None


def write_messages(out: Path, typestore: Any, messages: Iterable[RosMessage], *,
                   custom_data: dict[str, str] | None = None) -> dict[str, int]:
    """Write ``messages`` into a new bag at ``out``; returns the count per topic."""
    writer = BagWriter(out, typestore, custom_data=custom_data)
    try:
        for message in messages:
            writer.write(message)
    finally:
        writer.close()
    return writer.per_topic


def export_ros2(recording: Path, out: Path, *, distro: str = "jazzy",
                stamps: Stamps = "mapped") -> BagStats:
    """Convert the recording at ``recording`` into a new rosbag2 folder ``out``.

    Raises:
        RecordingError: the recording is missing or unreadable, holds nothing a ROS 2 topic
            carries, or ``out`` exists.
        ValueError: an unknown ``distro`` or ``stamps``.
    """
    typestore = typestore_for(distro)
    offsets = clock_offsets(recording) if stamps == "mapped" else {}
    if stamps == "mapped" and not offsets:
        raise RecordingError(f"{recording} holds no pose, odometry, scan, camera, map, plan "
                             "or status message: nothing to write into a ROS 2 bag")
    converter = Ros2Converter(typestore, stamps=stamps, offsets_ns=offsets)

    def messages() -> Iterable[RosMessage]:
        for msg in read_recording(recording):
            if msg.kind in KINDS:
                yield from converter.convert(msg.key, msg.payload, msg.log_time_ns)

    custom = {"convoy.source": recording.name, "convoy.stamps": stamps,
              "convoy.clock_offsets_ns": json.dumps(offsets, sort_keys=True)}
    per_topic = write_messages(out, typestore, messages(), custom_data=custom)
    if not per_topic:
        import shutil

        shutil.rmtree(out, ignore_errors=True)
        raise RecordingError(f"{recording} holds no message a ROS 2 topic carries")
    return BagStats(path=out, messages=sum(per_topic.values()), per_topic=per_topic,
                    skipped=converter.skipped, offsets_ns=offsets)
