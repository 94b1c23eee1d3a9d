"""``convoy viz``: a Foxglove WebSocket client sees the channels advertised and messages arrive."""

from __future__ import annotations

import json
import struct
import time
from pathlib import Path
from typing import Any

import pytest
from websockets.sync.client import connect

from convoy_runtime.engine.bus import MemoryBus, MemoryNetwork
from convoy_runtime.tools.operator.viz import TOPICS, start_viz
from protocols.keys import fleet_key, robot_key
from protocols.messages import (
    Column,
    ConvoyTopology,
    Goal,
    GoalList,
    LaserScan,
    OccupancyGrid,
    Pose2D,
    PoseEstimate,
    RobotState,
    RobotStatus,
    Role,
)
from protocols.messages import Path as PlannedPath
from tests.conftest import free_port

FLEET = "lab"
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
"""foxglove-sdk 0.30 speaks the protocol under the name ``foxglove.sdk.v1``; older servers
(and the published spec) call it ``foxglove.websocket.v1``. The client offers both."""
MESSAGE_DATA = 0x01


def _feed(bus: MemoryBus) -> None:
    ids = ("r0", "r1")
    bus.publish(fleet_key(FLEET, "topology"),
                ConvoyTopology(version=1, columns=(Column(robots=ids),)))
    for i, rid in enumerate(ids):
        bus.publish(robot_key(FLEET, rid, "pose"),
                    PoseEstimate(pose=Pose2D(x_m=1.0 - 0.5 * i, y_m=0.2)))
        bus.publish(robot_key(FLEET, rid, "status"), RobotStatus(
            robot_id=rid, role=Role.LEADER if i == 0 else Role.FOLLOWER,
            state=RobotState.RUNNING, index=i, gap_m=0.3 if i else None))
    bus.publish(robot_key(FLEET, "r0", "scan"), LaserScan(
        angle_min_rad=-2.0, angle_increment_rad=0.01, ranges_m=(1.0, 0.0, 2.0) * 100))
    bus.publish(fleet_key(FLEET, "map"), OccupancyGrid(
        resolution_m=0.05, width=20, height=10, cells=bytes([0, 100, 255] * 66 + [0, 0])))
    bus.publish(fleet_key(FLEET, "plan"), PlannedPath(
        poses=(Pose2D(x_m=1.0), Pose2D(x_m=2.0, y_m=1.0))))
    bus.publish(fleet_key(FLEET, "goals"), GoalList(goals=(Goal(name="A", x_m=2.0, y_m=1.0),)))


def _recv(ws: Any, timeout_s: float) -> Any:
    try:
        return ws.recv(timeout=timeout_s)
    except TimeoutError:
        return None


def _unknown_channel(frame: Any) -> bool:
    """Whether ``frame`` is the server's refusal of a subscription to a channel it does not know.

    foxglove-sdk may advertise a channel made while a client is connected a moment before it
    accepts subscriptions to it: a client that subscribes at once is refused and must ask again.
    """
    if not isinstance(frame, str):
        return False
    op = json.loads(frame)
    return bool(op["op"] == "status" and "unknown channel" in op.get("message", "").lower())


@pytest.mark.timeout(60)
def test_channels_are_advertised_and_messages_arrive(tmp_path: Path) -> None:
    net = MemoryNetwork()
    robots = MemoryBus("robots", net)
    viewer_bus = MemoryBus("viz", net)
    mcap_path = tmp_path / "view.mcap"
    served = start_viz(viewer_bus, FLEET, port=free_port(), mcap_path=mcap_path, rate_hz=20.0)
    try:
        with connect(f"ws://127.0.0.1:{served.port}", subprotocols=SUBPROTOCOLS,
                     open_timeout=10) as ws:
            assert ws.subprotocol in SUBPROTOCOLS
            channels: dict[str, dict[str, Any]] = {}
            deadline = time.monotonic() + 10
            while set(channels) < set(TOPICS) and time.monotonic() < deadline:
                frame = _recv(ws, 1.0)
                if isinstance(frame, str):
                    op = json.loads(frame)
                    if op["op"] == "advertise":
                        channels.update({c["topic"]: c for c in op["channels"]})
            assert set(TOPICS) <= set(channels), sorted(channels)
            assert channels["/convoy/robots"]["schemaName"] == "foxglove.SceneUpdate"
            assert channels["/convoy/scan"]["schemaName"] == "foxglove.LaserScan"
            assert channels["/convoy/map"]["schemaName"] == "foxglove.Grid"
            subs = {topic: i + 1 for i, topic in enumerate(TOPICS)}
            subscribe = json.dumps({"op": "subscribe", "subscriptions": [
                {"id": sid, "channelId": channels[topic]["id"]} for topic, sid in subs.items()]})
            ws.send(subscribe)
            # The scan is sent once when new, and the server may take its time to see the
            # subscription: the fleet publishes everything again every 0.2 s until each
            # subscription has had a message.
            arrived: dict[int, int] = {}
            fed_s = float("-inf")
            deadline = time.monotonic() + 10
            while len(arrived) < len(subs) and time.monotonic() < deadline:
                if time.monotonic() - fed_s >= 0.2:
                    _feed(robots)
                    fed_s = time.monotonic()
                frame = _recv(ws, 0.2)
                if _unknown_channel(frame):
                    ws.send(subscribe)
                if isinstance(frame, bytes) and frame[0] == MESSAGE_DATA:
                    sid, _log_time_ns = struct.unpack_from("<IQ", frame, 1)
                    arrived[sid] = len(frame) - 13
            missing = [t for t, sid in subs.items() if sid not in arrived]
            assert not missing, f"no message on {missing}"
            assert all(size > 0 for size in arrived.values())
        assert served.bridge.robots_seen == 2
    finally:
        served.close()
    from mcap.reader import make_reader

    with mcap_path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    assert set(TOPICS) <= {c.topic for c in summary.channels.values()}
    assert summary.statistics is not None and summary.statistics.message_count > 0


def test_a_taken_port_is_an_error_that_names_it() -> None:
    import socket

    from convoy_runtime.tools.operator.viz import VizError

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        sock.listen()
        port = sock.getsockname()[1]
        with pytest.raises(VizError, match=f"127.0.0.1:{port}"):
            start_viz(MemoryBus(), FLEET, port=port)
