"""``convoy ros2-bridge``: rmw_zenoh's key expressions, liveliness tokens and attachments, and
the REP-2016 type hashes, checked against values published by ROS 2 and captured from ROS 2
systems; then the live bridge end to end on a router.

Where the expected values come from (found with a code search of public repositories):

- ``ros2/rmw_zenoh``, ``docs/design.md`` ("Topic and Service name mapping to Zenoh key
  expressions", "Graph Cache", "Publishers"): the data keys of ``chatter`` (domain 0, and in
  the ``/robot1`` namespace), the ``listener`` node token, the ``talker`` publisher token, the
  attachment layout (8 + 8 + 1 + 16 bytes) and std_msgs/msg/String's type hash
  ``RIHS01_df668c74…``.
- A public project's C++ test that holds bytes captured from ``rmw_zenoh_cpp`` 0.2.13 (ROS 2
  Jazzy's ``demo_nodes_cpp`` talker on domain 87): the talker's publisher token and the
  attachment of its third sample, whose GID is the XXH3-128 of that token.
- Type hashes of the other types as printed by ROS 2 Jazzy systems and published in public
  captures: geometry_msgs/msg/Twist in the ``ros2 topic info --verbose`` output of the ROS 2
  turtlesim tutorial ("Understanding topics", a published copy), sensor_msgs/msg/LaserScan in
  the same command's output for a ``/scan`` topic, tf2_msgs/msg/TFMessage in captured
  liveliness tokens of ``/tf_static`` publishers, nav_msgs/msg/Odometry and OccupancyGrid in a
  capture of a TurtleBot3 + Nav2 simulation on rmw_zenoh; and geometry_msgs/msg/PoseStamped,
  sensor_msgs/msg/CompressedImage, diagnostic_msgs/msg/DiagnosticArray, nav_msgs/msg/Path and
  builtin_interfaces/msg/Time as listed from ROS 2 Jazzy's generated
  ``share/<package>/msg/<Name>.json`` files in public client libraries. These are not in a
  ``ros2/*`` repository; ``rosbags``' independent implementation is checked against them too.
"""

from __future__ import annotations

import json
import threading
import time
from typing import Any

import pytest

pytest.importorskip("rosbags")
pytest.importorskip("xxhash")

from convoy_runtime.tools.operator.ros2 import rmw_zenoh
from convoy_runtime.tools.operator.ros2.convert import ROS2_TYPES, typestore_for
from convoy_runtime.tools.operator.ros2.typehash import canonical_json, rihs01, type_description
from tests.conftest import RouterProcess

STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"

PUBLISHED_HASHES = {
    "std_msgs/msg/String": STRING_HASH,
    "geometry_msgs/msg/Twist":
        "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a",
    "geometry_msgs/msg/PoseStamped":
        "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8",
    "nav_msgs/msg/Odometry":
        "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    "nav_msgs/msg/OccupancyGrid":
        "RIHS01_8d348150c12913a31ee0ec170fbf25089e4745d17035792a1ba94d6f0bc0cfc7",
    "nav_msgs/msg/Path":
        "RIHS01_1957a5bb3cee5da65c4e52e52b65a93df227efce4c20f8458b36e73066ca334b",
    "sensor_msgs/msg/LaserScan":
        "RIHS01_64c191398013af96509d518dac71d5164f9382553fce5c1f8cca5be7924bd828",
    "sensor_msgs/msg/CompressedImage":
        "RIHS01_15640771531571185e2efc8a100baf923961a4d15d5569652e6cb6691e8e371a",
    "diagnostic_msgs/msg/DiagnosticArray":
        "RIHS01_5a8a36efb05fb25070fa0fb3810290c0e6cd4862b54a8fb975a1ee8dc55a333e",
    "tf2_msgs/msg/TFMessage":
        "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087",
    "builtin_interfaces/msg/Time":
        "RIHS01_b106235e25a4c5ed35098aa0a61a3ee9c9b18d197f398b0e4206cea9acf9c197",
}

# Captured from rmw_zenoh_cpp 0.2.13 (see the module docstring).
CAPTURED_TALKER_TOKEN = (
    "@ros2_lv/87/78cf7f7f723020cd89f943acf3eb2710/0/11/MP/%/%/talker/%chatter/"
    f"std_msgs::msg::dds_::String_/{STRING_HASH}/::,7:,:,:,,")
CAPTURED_TALKER_KEY = f"87/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
CAPTURED_ATTACHMENT = bytes.fromhex(
    "0300000000000000dca5f02d39ace8181031b1bb10e2fda68e3b7018e216540748")


@pytest.fixture(scope="module")
def jazzy() -> Any:
    return typestore_for("jazzy")


@pytest.mark.parametrize("msgtype", sorted(PUBLISHED_HASHES))
def test_type_hashes_match_ros2(jazzy: Any, msgtype: str) -> None:
    assert rihs01(jazzy.fielddefs, msgtype) == PUBLISHED_HASHES[msgtype]


def test_every_bridged_type_has_a_checked_hash(jazzy: Any) -> None:
    assert set(ROS2_TYPES) <= set(PUBLISHED_HASHES)
    # rosbags computes the same hashes with an implementation of its own.
    for msgtype in PUBLISHED_HASHES:
        assert rihs01(jazzy.fielddefs, msgtype) == jazzy.hash_rihs01(msgtype)


def test_hashes_are_the_same_from_the_humble_definitions(jazzy: Any) -> None:
    humble = typestore_for("humble")
    for msgtype in ROS2_TYPES:
        assert rihs01(humble.fielddefs, msgtype) == rihs01(jazzy.fielddefs, msgtype)


def test_canonical_json_of_a_type_description(jazzy: Any) -> None:
    """The text the hash is taken over: fixed key order, ', ' and ': ' separators, referenced
    types sorted and unrolled, no default values; byte and char fields by their IDL type."""
    text = canonical_json(type_description(jazzy.fielddefs, "builtin_interfaces/msg/Time"))
    assert text == (
        '{"type_description": {"type_name": "builtin_interfaces/msg/Time", "fields": '
        '[{"name": "sec", "type": {"type_id": 6, "capacity": 0, "string_capacity": 0, '
        '"nested_type_name": ""}}, {"name": "nanosec", "type": {"type_id": 7, "capacity": 0, '
        '"string_capacity": 0, "nested_type_name": ""}}]}, "referenced_type_descriptions": []}')
    grid = json.loads(canonical_json(type_description(jazzy.fielddefs,
                                                      "nav_msgs/msg/OccupancyGrid")))
    assert [t["type_name"] for t in grid["referenced_type_descriptions"]] == sorted(
        ["builtin_interfaces/msg/Time", "geometry_msgs/msg/Point", "geometry_msgs/msg/Pose",
         "geometry_msgs/msg/Quaternion", "nav_msgs/msg/MapMetaData", "std_msgs/msg/Header"])
    data = grid["type_description"]["fields"][2]
    assert data == {"name": "data", "type": {"type_id": 146, "capacity": 0,
                                             "string_capacity": 0, "nested_type_name": ""}}
    status = json.loads(canonical_json(type_description(
        jazzy.fielddefs, "diagnostic_msgs/msg/DiagnosticArray")))
    level = next(t for t in status["referenced_type_descriptions"]
                 if t["type_name"] == "diagnostic_msgs/msg/DiagnosticStatus")["fields"][0]
    assert level["name"] == "level" and level["type"]["type_id"] == 16  # byte → octet
    odom = json.loads(canonical_json(type_description(jazzy.fielddefs, "nav_msgs/msg/Odometry")))
    cov = next(t for t in odom["referenced_type_descriptions"]
               if t["type_name"] == "geometry_msgs/msg/PoseWithCovariance")["fields"][1]
    assert cov["type"] == {"type_id": 59, "capacity": 36, "string_capacity": 0,
                           "nested_type_name": ""}  # float64[36]


def test_data_keys_match_the_design_document() -> None:
    assert rmw_zenoh.topic_key(0, "/chatter", "std_msgs/msg/String", STRING_HASH) == (
        f"0/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}")
    assert rmw_zenoh.topic_key(0, "/robot1/chatter", "std_msgs/msg/String", STRING_HASH) == (
        f"0/robot1/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}")
    assert rmw_zenoh.topic_key(87, "/chatter", "std_msgs/msg/String",
                               STRING_HASH) == CAPTURED_TALKER_KEY
    for bad in ("chatter", "/a//b", "/a/"):
        with pytest.raises(ValueError, match="fully qualified"):
            rmw_zenoh.topic_key(0, bad, "std_msgs/msg/String", STRING_HASH)
    with pytest.raises(ValueError, match=r"0\.\.232"):
        rmw_zenoh.topic_key(233, "/chatter", "std_msgs/msg/String", STRING_HASH)
    with pytest.raises(ValueError, match="package/msg/Name"):
        rmw_zenoh.dds_type_name("String")


def test_liveliness_tokens_match_the_design_document_and_a_capture() -> None:
    assert rmw_zenoh.node_token(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "listener") == (
        "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener")
    assert rmw_zenoh.publisher_token(
        2, "8b20917502ee955ac4476e0266340d5c", 0, 10, "talker", "/chatter",
        "std_msgs/msg/String", STRING_HASH, rmw_zenoh.Qos(depth=7)) == (
        "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
        f"std_msgs::msg::dds_::String_/{STRING_HASH}/::,7:,:,:,,")
    assert rmw_zenoh.publisher_token(
        87, "78cf7f7f723020cd89f943acf3eb2710", 0, 11, "talker", "/chatter",
        "std_msgs/msg/String", STRING_HASH, rmw_zenoh.Qos(depth=7)) == CAPTURED_TALKER_TOKEN
    assert rmw_zenoh.node_token(0, "ab", 3, "n", namespace="/robots/a") == (
        "@ros2_lv/0/ab/3/3/NN/%/%robots%a/n")


def test_qos_in_compact_form() -> None:
    q = rmw_zenoh
    assert q.qos_keyexpr(q.Qos(depth=10)) == "::,10:,:,:,,"
    assert q.qos_keyexpr(q.DEFAULT_QOS) == "::,:,:,:,,"
    # The capture's /tf_static publisher (transient local, depth 1) and /rosout-like profiles.
    assert q.qos_keyexpr(q.Qos(durability=q.Durability.TRANSIENT_LOCAL, depth=1)) == (
        ":1:,1:,:,:,,")
    assert q.qos_keyexpr(q.Qos(reliability=q.Reliability.BEST_EFFORT, depth=5)) == (
        "2::,5:,:,:,,")


def test_attachment_layout_and_gid_match_a_capture() -> None:
    gid = rmw_zenoh.gid_of(CAPTURED_TALKER_TOKEN)
    got = rmw_zenoh.parse_attachment(CAPTURED_ATTACHMENT)
    assert got.sequence == 3
    assert got.gid == gid  # the GID is the XXH3-128 of the publisher's token
    assert 1.7e18 < got.timestamp_ns < 1.9e18  # ns since the epoch (2024..2030)
    assert rmw_zenoh.attachment(3, got.timestamp_ns, gid) == CAPTURED_ATTACHMENT
    assert rmw_zenoh.ATTACHMENT_SIZE == 33
    with pytest.raises(ValueError, match="33 bytes"):
        rmw_zenoh.parse_attachment(CAPTURED_ATTACHMENT[:-1])
    with pytest.raises(ValueError, match="GID length"):
        rmw_zenoh.parse_attachment(CAPTURED_ATTACHMENT[:16] + b"\x0f" + CAPTURED_ATTACHMENT[17:])
    with pytest.raises(ValueError, match="16 bytes"):
        rmw_zenoh.attachment(1, 2, b"short")


def _wait(predicate: Any, timeout_s: float = 20.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return bool(predicate())


@pytest.mark.integration
@pytest.mark.timeout(90)
def test_live_bridge_publishes_rmw_zenoh_samples(router: RouterProcess, jazzy: Any) -> None:
    """A robot's odometry, pose and status through the bridge, as a ROS 2 subscriber on the
    same router would see it: keys, tokens, attachments and CDR payloads."""
    import zenoh

    from convoy_runtime.engine.bus.zenoh_bus import ZenohBus
    from convoy_runtime.tools.operator.ros2.bridge import Ros2Bridge
    from tests.conftest import zenoh_settings

    robot = ZenohBus(zenoh_settings(router), node_id="r1")
    bridge_bus = ZenohBus(zenoh_settings(router), node_id="operator-ros2-bridge")
    ros = ZenohBus(zenoh_settings(router), node_id="ros-side")
    samples: list[tuple[str, bytes, bytes | None]] = []
    tokens: dict[str, bool] = {}
    lock = threading.Lock()

    def on_sample(sample: Any) -> None:
        att = sample.attachment
        with lock:
            samples.append((str(sample.key_expr), sample.payload.to_bytes(),
                            att.to_bytes() if att is not None else None))

    def on_token(sample: Any) -> None:
        with lock:
            tokens[str(sample.key_expr)] = sample.kind == zenoh.SampleKind.PUT

    data_sub = ros.session.declare_subscriber("0/**", on_sample)
    token_sub = ros.session.liveliness().declare_subscriber("@ros2_lv/0/**", on_token,
                                                            history=True)
    bridge = Ros2Bridge(bridge_bus, "demo", session=bridge_bus.session, domain=0)
    try:
        _check_live(bridge, robot, samples, tokens, lock, jazzy)
    finally:
        bridge.close()
        data_sub.undeclare()
        token_sub.undeclare()
        for bus in (robot, bridge_bus, ros):
            bus.close()


def _check_live(bridge: Any, robot: Any, samples: list[tuple[str, bytes, bytes | None]],
                tokens: dict[str, bool], lock: threading.Lock, jazzy: Any) -> None:
    from protocols.keys import robot_key
    from protocols.messages import Odometry, Pose2D, PoseEstimate, RobotState, RobotStatus, Role

    stop = threading.Event()
    offset_ns = -7_000_000_000  # the robot's clock is 7 s behind: stamps are mapped

    def publish() -> None:
        i = 0
        while not stop.wait(0.05):
            now = time.time_ns() + offset_ns
            robot.publish(robot_key("demo", "r1", "odom"),
                          Odometry(pose=Pose2D(x_m=0.01 * i, yaw_rad=0.1), stamp_ns=now, seq=i,
                                   sender="r1"))
            robot.publish(robot_key("demo", "r1", "pose"),
                          PoseEstimate(pose=Pose2D(x_m=1 + 0.01 * i, y_m=2.0), stamp_ns=now,
                                       seq=i, sender="r1"))
            if i % 5 == 0:
                robot.publish(robot_key("demo", "r1", "status"), RobotStatus(
                    robot_id="r1", role=Role.LEADER, state=RobotState.RUNNING, stamp_ns=now,
                    seq=i, sender="r1"))
            i += 1

    thread = threading.Thread(target=publish, daemon=True)
    try:
        bridge.start()
        thread.start()
        odom_key = rmw_zenoh.topic_key(0, "/r1/odom", "nav_msgs/msg/Odometry",
                                       PUBLISHED_HASHES["nav_msgs/msg/Odometry"])

        def enough() -> bool:
            with lock:
                return sum(k == odom_key for k, _, _ in samples) >= 10
        assert _wait(enough), sorted({k for k, _, _ in samples})
        node_token = f"@ros2_lv/0/{bridge.zid}/0/0/NN/%/%/convoy_bridge"
        assert _wait(lambda: tokens.get(node_token) is True), sorted(tokens)
    finally:
        stop.set()
        thread.join(timeout=5)
    with lock:
        got, live_tokens = list(samples), dict(tokens)
    keys = {k for k, _, _ in got}
    for topic, msgtype in (("/tf", "tf2_msgs/msg/TFMessage"),
                           ("/r1/odom", "nav_msgs/msg/Odometry"),
                           ("/r1/pose", "geometry_msgs/msg/PoseStamped"),
                           ("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray")):
        assert rmw_zenoh.topic_key(0, topic, msgtype, PUBLISHED_HASHES[msgtype]) in keys, topic
    # Every data key has one publisher token (MP) naming it, and its samples carry that
    # token's GID with sequence numbers 1, 2, 3, ... in order.
    publishers = {}
    for token, alive in live_tokens.items():
        parts = token.split("/")
        if parts[5] == "MP" and alive:
            topic = parts[9].replace("%", "/")
            msgtype = parts[10].replace("::msg::dds_::", "/msg/").rstrip("_")
            publishers[rmw_zenoh.topic_key(0, topic, msgtype, parts[11])] = token
    assert keys <= set(publishers)
    for key in keys:
        atts = [rmw_zenoh.parse_attachment(a) for k, _, a in got if k == key and a is not None]
        assert len(atts) == sum(k == key for k, _, _ in got)
        assert {a.gid for a in atts} == {rmw_zenoh.gid_of(publishers[key])}
        seqs = [a.sequence for a in atts]
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
        assert all(abs(a.timestamp_ns - time.time_ns()) < 60 * 10**9 for a in atts)
    # The payloads are CDR that both type stores read; stamps on this machine's clock.
    humble = typestore_for("humble")
    odoms = [p for k, p, _ in got if k == odom_key]
    for store in (jazzy, humble):
        xs = []
        for payload in odoms:
            msg = store.deserialize_cdr(payload, "nav_msgs/msg/Odometry")
            assert msg.header.frame_id == "r1/odom" and msg.child_frame_id == "r1/base_link"
            stamp_ns = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
            assert abs(stamp_ns - time.time_ns()) < 30 * 10**9  # mapped, not 7 s behind
            xs.append(msg.pose.pose.position.x)
        assert xs == sorted(xs)
    bridge.close()
    gone = [*publishers.values(), f"@ros2_lv/0/{bridge.zid}/0/0/NN/%/%/convoy_bridge"]
    assert _wait(lambda: all(not tokens.get(t, True) for t in gone))


def test_bridge_refuses_bad_arguments() -> None:
    from convoy_runtime.engine.bus import MemoryBus
    from convoy_runtime.tools.operator.ros2.bridge import Ros2Bridge

    class _Session:
        class info:
            @staticmethod
            def zid() -> str:
                return "ab"

    with pytest.raises(ValueError, match="ROS_DOMAIN_ID"):
        Ros2Bridge(MemoryBus("x"), "demo", session=_Session(), domain=300)
    with pytest.raises(ValueError, match="node name"):
        Ros2Bridge(MemoryBus("x"), "demo", session=_Session(), node="9lives")
    with pytest.raises(ValueError, match="distribution"):
        Ros2Bridge(MemoryBus("x"), "demo", session=_Session(), distro="noetic")


def test_cli_ros2_bridge_help_and_bad_arguments() -> None:
    from typer.testing import CliRunner

    import convoy_runtime.cli.ros2  # noqa: F401  (registers the command)
    from convoy_runtime.cli.main import app

    runner = CliRunner()
    shown = runner.invoke(app, ["ros2-bridge", "--help"])
    assert shown.exit_code == 0
    assert "convoy ros2-bridge --domain 3" in shown.output
    bad = runner.invoke(app, ["ros2-bridge", "--domain", "300"])
    assert bad.exit_code == 2 and "ROS_DOMAIN_ID" in bad.output
    bad = runner.invoke(app, ["ros2-bridge", "--node", "my-node"])
    assert bad.exit_code == 2 and "node name" in bad.output


@pytest.mark.integration
@pytest.mark.timeout(90)
def test_cli_ros2_bridge_names_an_absent_ros_router(router: RouterProcess) -> None:
    import subprocess
    import sys

    from tests.conftest import REPO_ROOT, free_port, subprocess_env

    absent = f"tcp/127.0.0.1:{free_port()}"
    done = subprocess.run(
        [sys.executable, "-m", "convoy_runtime.cli", "ros2-bridge", "--connect",
         router.endpoint, "--ros-connect", absent],
        capture_output=True, text=True, timeout=60, env=subprocess_env(), cwd=REPO_ROOT,
        stdin=subprocess.DEVNULL, check=False)
    assert done.returncode == 3, done.stdout + done.stderr
    assert f"no ROS 2 router at {absent}" in done.stderr.replace("\n", " ")
    assert "--ros-connect" in done.stderr
