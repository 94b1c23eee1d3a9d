"""rmw_zenoh's wire conventions, as its design document (``ros2/rmw_zenoh``, ``docs/design.md``)
describes them, for ROS 2 Jazzy's ``rmw_zenoh_cpp``.

**Data keys**: ``<domain_id>/<fully qualified topic, no leading slash>/<DDS type name>/<type
hash>``, e.g. ``0/r1/odom/nav_msgs::msg::dds_::Odometry_/RIHS01_3cc9…``. The DDS type name of
``pkg/msg/Name`` is ``pkg::msg::dds_::Name_``; the hash is REP-2016's RIHS01
(:mod:`.typehash`). The payload is the message in CDR (encapsulation header included).

**Liveliness tokens** (the ROS graph: ``ros2 node list``, ``ros2 topic list``)::

    @ros2_lv/<domain>/<zid>/<node_id>/<node_id>/NN/<enclave>/<namespace>/<node name>
    @ros2_lv/<domain>/<zid>/<node_id>/<entity_id>/MP/<enclave>/<namespace>/<node name>/
        <topic>/<DDS type name>/<type hash>/<qos>

with ``/`` in names replaced by ``%`` (the root namespace and enclave are ``%``), ``zid`` the
Zenoh session id in hex, and ``<qos>`` rmw_zenoh's compact QoS form
(:func:`qos_keyexpr`): each policy written only where it differs from rmw_zenoh's default
(reliable, volatile, keep-last 42, infinite deadline, lifespan and lease, automatic
liveliness), e.g. ``::,10:,:,:,,`` for keep-last 10.

**Attachment** of every sample, 33 bytes: sequence number (int64 LE), source timestamp (ns
since the epoch, int64 LE), the GID's length (one byte, 16) and the publisher's GID. As in
rmw_zenoh, the GID is the 128-bit XXH3 hash of the publisher's liveliness token (its low 64
bits then its high 64 bits, little-endian).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum

ADMIN_SPACE = "@ros2_lv"
GID_SIZE = 16
_ATTACHMENT = struct.Struct(f"<qqB{GID_SIZE}s")
ATTACHMENT_SIZE = _ATTACHMENT.size


class Reliability(IntEnum):
    """``rmw_qos_reliability_policy_e``."""

    SYSTEM_DEFAULT = 0
    RELIABLE = 1
    BEST_EFFORT = 2


class Durability(IntEnum):
    """``rmw_qos_durability_policy_e``."""

    SYSTEM_DEFAULT = 0
    TRANSIENT_LOCAL = 1
    VOLATILE = 2


class History(IntEnum):
    """``rmw_qos_history_policy_e``."""

    SYSTEM_DEFAULT = 0
    KEEP_LAST = 1
    KEEP_ALL = 2


@dataclass(frozen=True, slots=True)
class Qos:
    """The QoS policies a liveliness token carries (deadline, lifespan and liveliness are left
    at rmw_zenoh's defaults: infinite, automatic)."""

    reliability: Reliability = Reliability.RELIABLE
    durability: Durability = Durability.VOLATILE
    history: History = History.KEEP_LAST
    depth: int = 10


DEFAULT_QOS = Qos(depth=42)
"""rmw_zenoh's default profile: a policy equal to it is left empty in the token."""


def qos_keyexpr(qos: Qos) -> str:
    """rmw_zenoh's compact form of ``qos``:
    ``<rel>:<dur>:<hist>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:<liveliness>,<s>,<ns>``."""

    def part(value: int, default: int) -> str:
        return "" if value == default else str(int(value))

    d = DEFAULT_QOS
    return (f"{part(qos.reliability, d.reliability)}:{part(qos.durability, d.durability)}:"
            f"{part(qos.history, d.history)},{part(qos.depth, d.depth)}:,:,:,,")


def mangle(name: str) -> str:
    """A name as one key chunk: every ``/`` becomes ``%``."""
    return name.replace("/", "%")


def dds_type_name(msgtype: str) -> str:
    """``nav_msgs/msg/Odometry`` → ``nav_msgs::msg::dds_::Odometry_``."""
    parts = msgtype.split("/")
    if len(parts) != 3 or not all(parts):
        raise ValueError(f"{msgtype!r} is not a ROS 2 type name (package/msg/Name)")
    package, kind, name = parts
    return f"{package}::{kind}::dds_::{name}_"


def check_domain(domain: int) -> int:
    """``domain`` if it is a valid ROS_DOMAIN_ID (0..232), else :class:`ValueError`."""
    if not 0 <= domain <= 232:
        raise ValueError(f"ROS_DOMAIN_ID must be 0..232, not {domain}")
    return domain


def topic_key(domain: int, topic: str, msgtype: str, type_hash: str) -> str:
    """The Zenoh key a publisher of ``topic`` (fully qualified, e.g. ``/r1/odom``) puts on."""
    if not topic.startswith("/") or "//" in topic or topic.endswith("/"):
        raise ValueError(f"{topic!r} is not a fully qualified ROS 2 topic name")
    return f"{check_domain(domain)}/{topic.strip('/')}/{dds_type_name(msgtype)}/{type_hash}"


def node_token(domain: int, zid: str, node_id: int, name: str, *, namespace: str = "/",
               enclave: str = "/") -> str:
    """The liveliness token of a node."""
    return "/".join((ADMIN_SPACE, str(check_domain(domain)), zid, str(node_id), str(node_id),
                     "NN", mangle(enclave), mangle(namespace), mangle(name)))


def publisher_token(domain: int, zid: str, node_id: int, entity_id: int, node: str,
                    topic: str, msgtype: str, type_hash: str, qos: Qos, *,
                    namespace: str = "/", enclave: str = "/") -> str:
    """The liveliness token of a publisher of ``topic`` in node ``node``."""
    return "/".join((ADMIN_SPACE, str(check_domain(domain)), zid, str(node_id), str(entity_id),
                     "MP", mangle(enclave), mangle(namespace), mangle(node), mangle(topic),
                     dds_type_name(msgtype), type_hash, qos_keyexpr(qos)))


def gid_of(token: str) -> bytes:
    """The 16-byte GID rmw_zenoh derives from an entity's liveliness token."""
    import xxhash

    value = xxhash.xxh3_128_intdigest(token.encode())
    return struct.pack("<QQ", value & 0xFFFF_FFFF_FFFF_FFFF, value >> 64)


def attachment(sequence: int, timestamp_ns: int, gid: bytes) -> bytes:
    """The 33-byte attachment of one sample."""
    if len(gid) != GID_SIZE:
        raise ValueError(f"a GID has {GID_SIZE} bytes, not {len(gid)}")
    return _ATTACHMENT.pack(sequence, timestamp_ns, GID_SIZE, gid)


@dataclass(frozen=True, slots=True)
class Attachment:
    """A sample's attachment, read back."""

    sequence: int
    timestamp_ns: int
    gid: bytes


def parse_attachment(data: bytes) -> Attachment:
    """Read an attachment; :class:`ValueError` if it is not rmw_zenoh's layout."""
    if len(data) != ATTACHMENT_SIZE:
        raise ValueError(f"an rmw_zenoh attachment has {ATTACHMENT_SIZE} bytes, not {len(data)}")
    sequence, timestamp_ns, size, gid = _ATTACHMENT.unpack(data)
    if size != GID_SIZE:
        raise ValueError(f"GID length byte is {size}, expected {GID_SIZE}")
    return Attachment(sequence, timestamp_ns, gid)
