"""``convoy ros2-bridge``: the live fleet as ROS 2 topics on rmw_zenoh's key space.

The bridge subscribes to every key of the fleet (raw bytes, as ``convoy record`` does), turns
each payload into ROS 2 messages with the same converter as the bag export (topics, frames and
stamps: :mod:`.convert`; stamps mapped onto this machine's clock as they arrive), serializes
them to CDR and puts them on the keys rmw_zenoh uses (:mod:`.rmw_zenoh`), each with its
33-byte attachment. It declares one ROS 2 node (``/convoy_bridge`` by default) and a publisher
liveliness token per topic, the tokens from which rmw_zenoh builds its ROS graph (what
``ros2 node list`` / ``ros2 topic list`` show on a machine running ``rmw_zenoh_cpp``, Jazzy,
on the same Zenoh network; that last step needs a ROS 2 install and is not verified here:
``docs/ros2.md``).

Publishers are plain Zenoh publishers: late-joining ROS subscribers get no history (a
transient-local ``/map`` subscriber such as Nav2's waits for the next map, about 1 s).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from convoy_runtime.engine.bus import Bus, Subscription
from convoy_runtime.tools.operator.ros2 import rmw_zenoh
from convoy_runtime.tools.operator.ros2.convert import (
    DIAGNOSTICS_TOPIC,
    IMAGE_TYPE,
    MAP_TOPIC,
    SCAN_TYPE,
    TF_TOPIC,
    Ros2Converter,
    RosMessage,
    typestore_for,
)
from convoy_runtime.tools.operator.ros2.typehash import rihs01
from protocols.keys import fleet_wildcard

log = logging.getLogger(__name__)

NODE_ID = 0
"""The node's id within the bridge's session (its entities are numbered from 1)."""


def check_node_name(node: str) -> str:
    """``node`` if it is a valid ROS 2 node name, else :class:`ValueError`."""
    if not node or not node.isascii() or not node.replace("_", "a").isalnum() or (
            node[0].isdigit()):
        raise ValueError(f"invalid ROS 2 node name {node!r}: use letters, digits and _, not "
                         "starting with a digit")
    return node


def qos_for(msg: RosMessage) -> rmw_zenoh.Qos:
    """The QoS a topic is announced with: sensor data best effort, tf and the rest reliable."""
    if msg.msgtype in (SCAN_TYPE, IMAGE_TYPE):
        return rmw_zenoh.Qos(reliability=rmw_zenoh.Reliability.BEST_EFFORT, depth=5)
    if msg.topic == TF_TOPIC:
        return rmw_zenoh.Qos(depth=100)
    if msg.topic in (MAP_TOPIC, DIAGNOSTICS_TOPIC):
        return rmw_zenoh.Qos(depth=1)
    return rmw_zenoh.Qos(depth=10)


@dataclass
class _Publisher:
    key: str
    token_key: str
    gid: bytes
    publisher: Any
    token: Any
    sequence: int = 0


class Ros2Bridge:
    """Publishes ``fleet``'s traffic on ``session`` the way rmw_zenoh publishers do.

    Args:
        bus: where the fleet is (its raw samples are read).
        fleet: the fleet id.
        session: the Zenoh session to publish on (the bus's own, or one on the ROS router).
        domain: ROS_DOMAIN_ID (0..232).
        node: the ROS 2 node name of the bridge.
        distro: message definitions and hashes of this ROS 2 distribution (Jazzy: the first
            with type hashes and rmw_zenoh).
        clock: this machine's clock for receive times and attachment timestamps (ns).
    """

    def __init__(self, bus: Bus, fleet: str, *, session: Any, domain: int = 0,
                 node: str = "convoy_bridge", distro: str = "jazzy",
                 clock: Callable[[], int] = time.time_ns) -> None:
        rmw_zenoh.check_domain(domain)
        check_node_name(node)
        self._bus = bus
        self._fleet = fleet
        self._session = session
        self._domain = domain
        self._node = node
        self._clock = clock
        self._typestore = typestore_for(distro)
        self._converter = Ros2Converter(self._typestore)
        self._lock = threading.Lock()
        self._hashes: dict[str, str] = {}
        self.zid = str(session.info.zid())
        self.publishers: dict[str, _Publisher] = {}
        self.sent: dict[str, int] = {}
        self._node_token: Any = None
        self._subs: list[Subscription] = []
        self._closed = False

    def node_token_key(self) -> str:
        """The bridge node's liveliness token."""
        return rmw_zenoh.node_token(self._domain, self.zid, NODE_ID, self._node)

    def start(self) -> None:
        """Declare the node and start forwarding the fleet's samples."""
        self._node_token = self._session.liveliness().declare_token(self.node_token_key())
        self._subs.append(self._bus.subscribe_raw(fleet_wildcard(self._fleet), self.on_sample))

    def type_hash(self, msgtype: str) -> str:
        """The RIHS01 hash of ``msgtype`` (computed once)."""
        found = self._hashes.get(msgtype)
        if found is None:
            found = self._hashes[msgtype] = rihs01(self._typestore.fielddefs, msgtype)
        return found

    def _publisher(self, msg: RosMessage) -> _Publisher:
        found = self.publishers.get(msg.topic)
        if found is not None:
            return found
        import zenoh

        type_hash = self.type_hash(msg.msgtype)
        qos = qos_for(msg)
        key = rmw_zenoh.topic_key(self._domain, msg.topic, msg.msgtype, type_hash)
        token_key = rmw_zenoh.publisher_token(self._domain, self.zid, NODE_ID,
                                              len(self.publishers) + 1, self._node, msg.topic,
                                              msg.msgtype, type_hash, qos)
        reliability = (zenoh.Reliability.BEST_EFFORT
                       if qos.reliability is rmw_zenoh.Reliability.BEST_EFFORT
                       else zenoh.Reliability.RELIABLE)
        publisher = self._session.declare_publisher(
            key, congestion_control=zenoh.CongestionControl.DROP, reliability=reliability)
        token = self._session.liveliness().declare_token(token_key)
        found = _Publisher(key, token_key, rmw_zenoh.gid_of(token_key), publisher, token)
        self.publishers[msg.topic] = found
        return found

    def publish(self, msg: RosMessage) -> None:
        """Serialize ``msg`` and put it on its topic's key with the attachment."""
        data = bytes(self._typestore.serialize_cdr(msg.msg, msg.msgtype))
        pub = self._publisher(msg)
        pub.sequence += 1
        pub.publisher.put(data, attachment=rmw_zenoh.attachment(pub.sequence, self._clock(),
                                                                pub.gid))
        self.sent[msg.topic] = self.sent.get(msg.topic, 0) + 1

    def on_sample(self, key: str, payload: bytes) -> None:
        """One fleet sample (transport thread): convert and publish its ROS 2 messages."""
        recv_ns = self._clock()
        with self._lock:
            if self._closed:
                return
            try:
                for msg in self._converter.convert(key, payload, recv_ns):
                    self.publish(msg)
            except Exception:  # the transport thread must not raise; the sample is dropped
                log.exception("ros2-bridge: a sample on %s was not forwarded", key)

    def close(self) -> None:
        """Stop forwarding; undeclare the tokens and publishers (idempotent)."""
        for sub in self._subs:
            sub.close()
        self._subs.clear()
        with self._lock:
            if self._closed:
                return
            self._closed = True
            for pub in self.publishers.values():
                pub.token.undeclare()
                pub.publisher.undeclare()
            if self._node_token is not None:
                self._node_token.undeclare()
