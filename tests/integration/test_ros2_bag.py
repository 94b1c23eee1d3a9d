"""``convoy export ros2`` / ``convoy record --ros2``: a recording as a rosbag2 folder, read back
with two third-party readers (``rosbags``' AnyReader with the Humble and Jazzy type stores,
``mcap-ros2-support``'s decoder) and compared value by value with the source recording."""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("rosbags")
pytest.importorskip("mcap_ros2")

import yaml
from typer.testing import CliRunner

import convoy_runtime.cli.operate
import convoy_runtime.cli.ros2  # noqa: F401  (registers `convoy export`)
from convoy_runtime.cli.main import app
from convoy_runtime.tools.operator import RecordingError
from convoy_runtime.tools.operator.record import McapRecorder, read_recording
from convoy_runtime.tools.operator.ros2.bag import export_ros2
from convoy_runtime.tools.operator.ros2.convert import status_values
from protocols import geometry
from protocols.codec import decode, encode
from protocols.keys import fleet_key, robot_key
from protocols.messages import (
    MESSAGE_BY_KIND,
    CameraFrame,
    LaserScan,
    MapCorrection,
    OccupancyGrid,
    Odometry,
    Pose2D,
    PoseEstimate,
    RobotState,
    RobotStatus,
    Role,
    Twist2D,
)
from protocols.messages import Path as PlannedPath
from tests.conftest import RouterProcess

FLEET = "lab"
T0 = 1_700_000_000_000_000_000
#: Each robot's clock runs this far from the recorder's (r2's by -3.5 s: NTP-less Pis).
CLOCK_OFFSET_NS = {"r1": 200_000_000, "r2": -3_500_000_000}
LATENCY_NS = 2_000_000
MAPPER_CLOCK_NS = 5_000_000_000
JPEG = b"\xff\xd8\xff\xe0" + bytes(range(256)) * 3 + b"\xff\xd9"


def _synthetic_recording(path: Path) -> None:
    """A two-robot run written with the project's own recorder: 2 s at 10 Hz of every kind the
    bag carries, with the robots' clocks offset from the recorder's."""
    rec = McapRecorder(path, fleet=FLEET)
    for i in range(20):
        recv = T0 + i * 100_000_000
        for j, robot in enumerate(("r1", "r2")):
            stamp = recv - LATENCY_NS - CLOCK_OFFSET_NS[robot] - (i % 3) * 1_000_000
            odom_pose = Pose2D(x_m=0.1 * i, y_m=0.02 * i * (j + 1), yaw_rad=0.05 * i - j)
            map_pose = compose(Pose2D(x_m=-1.0 * j, y_m=0.5, yaw_rad=0.3), odom_pose)
            msgs = [
                (robot_key(FLEET, robot, "odom"),
                 Odometry(pose=odom_pose, twist=Twist2D(v_mps=0.3, omega_radps=0.1 * j),
                          left_m=0.1 * i, right_m=0.11 * i, stamp_ns=stamp, seq=i,
                          sender=robot)),
                (robot_key(FLEET, robot, "pose"),
                 PoseEstimate(pose=map_pose, twist=Twist2D(v_mps=0.3), stamp_ns=stamp + 1,
                              seq=i, sender=robot)),
                (robot_key(FLEET, robot, "status"),
                 RobotStatus(robot_id=robot, role=Role.LEADER if j == 0 else Role.FOLLOWER,
                             state=RobotState.RUNNING if i < 15 else RobotState.HOLD,
                             index=j, predecessor=None if j == 0 else "r1",
                             faults=() if i < 15 else ("predecessor_stale",),
                             link_ages_s={"arduino": 0.01 * i}, rejected={"bus:pose:stale": i},
                             pose=map_pose, v_mps=0.3, gap_m=None if j == 0 else 0.42 + i,
                             controller="delay", stamp_ns=stamp + 2, seq=i, sender=robot)),
            ]
            if robot == "r1":
                msgs.append((robot_key(FLEET, robot, "scan"), LaserScan(
                    angle_min_rad=-2.0, angle_increment_rad=0.01,
                    ranges_m=tuple(0.0 if k % 7 == 0 else 0.5 + 0.001 * k + 0.01 * i
                                   for k in range(400)),
                    odom_pose=odom_pose, stamp_ns=stamp + 3, seq=i, sender=robot)))
            if robot == "r2" and i % 5 == 0:
                msgs.append((robot_key(FLEET, robot, "camera"), CameraFrame(
                    width=64, height=48, data=JPEG + bytes([i]), stamp_ns=stamp + 4, seq=i,
                    sender=robot)))
            for k, (key, msg) in enumerate(msgs):
                rec.add(key, encode(msg), recv + j * 1000 + k * 10)
        if i == 19:
            # The mapper's first correction of r1, on the mapper's clock (5 s ahead), after
            # r1's last pose: from then on it is r1's map → odom.
            rec.add(robot_key(FLEET, "r1", "correction"), encode(MapCorrection(
                map_from_odom=Pose2D(x_m=0.25, y_m=0.5, yaw_rad=0.31),
                stamp_ns=recv + MAPPER_CLOCK_NS, seq=1, sender="offboard")), recv + 50_000)
        if i % 10 == 0:
            cells = bytes((-1 if (x + y) % 5 == 0 else (x * 7 + y) % 101) & 0xFF
                          for y in range(12) for x in range(16))
            rec.add(fleet_key(FLEET, "map"), encode(OccupancyGrid(
                resolution_m=0.05, width=16, height=12, origin_x_m=-0.4, origin_y_m=-0.3,
                cells=cells, stamp_ns=recv - 5_000_000, seq=i, sender="offboard")), recv + 7)
            rec.add(fleet_key(FLEET, "plan"), encode(PlannedPath(
                poses=tuple(Pose2D(x_m=0.2 * k, y_m=0.1 * i, yaw_rad=0.01 * k)
                            for k in range(30)),
                goal_name="g1", stamp_ns=recv - 4_000_000, seq=i, sender="offboard")), recv + 8)
    rec.add(robot_key(FLEET, "r1", "cmd"), b'{"not": "converted"}', T0)
    rec.add_presence(robot_key(FLEET, "r1", "alive"), True, T0)
    rec.close()


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Any]:
    folder = tmp_path_factory.mktemp("ros2")
    recording = folder / "run.mcap"
    _synthetic_recording(recording)
    bag = folder / "bag"
    stats = export_ros2(recording, bag)
    return recording, bag, stats


def _source(recording: Path) -> dict[str, list[tuple[int, Any]]]:
    """Decoded source messages per key, with their receive times."""
    out: dict[str, list[tuple[int, Any]]] = {}
    for m in read_recording(recording):
        if m.kind in MESSAGE_BY_KIND and m.kind != "cmd":
            out.setdefault(m.key, []).append((m.log_time_ns, decode(m.payload,
                                                                     MESSAGE_BY_KIND[m.kind])))
    return out


def _offsets(src: dict[str, list[tuple[int, Any]]]) -> dict[str, int]:
    """Per source, the smallest receive − stamp (what the export maps each clock by)."""
    offsets: dict[str, int] = {}
    for key, items in src.items():
        # convoy/@v1/<fleet>/<robot>/<subject> → the robot; convoy/@v1/<fleet>/map → "map";
        # a robot's correction is stamped by the mapper's clock: "correction".
        parts = key.split("/")
        source = "correction" if parts[-1] == "correction" else parts[3]
        for recv, msg in items:
            offsets[source] = min(offsets.get(source, recv - msg.stamp_ns), recv - msg.stamp_ns)
    return offsets


def compose(a: Pose2D, b: Pose2D) -> Pose2D:
    """``a ∘ b`` of two message poses (protocols.geometry works on tuples)."""
    x, y, yaw = geometry.compose((a.x_m, a.y_m, a.yaw_rad), (b.x_m, b.y_m, b.yaw_rad))
    return Pose2D(x_m=x, y_m=y, yaw_rad=yaw)


def _ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _get(obj: Any, name: str) -> Any:
    return obj[name] if isinstance(obj, dict) else getattr(obj, name)


def _yaw(q: Any) -> float:
    return 2.0 * math.atan2(_get(q, "z"), _get(q, "w"))


def _f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def _pose_of(ros_pose: Any) -> Pose2D:
    p = _get(ros_pose, "position")
    return Pose2D(x_m=_get(p, "x"), y_m=_get(p, "y"), yaw_rad=_yaw(_get(ros_pose, "orientation")))


def _same_pose(a: Pose2D, b: Pose2D, tol: float = 1e-9) -> bool:
    return (abs(a.x_m - b.x_m) <= tol and abs(a.y_m - b.y_m) <= tol
            and abs(math.remainder(a.yaw_rad - b.yaw_rad, math.tau)) <= tol)


def _check_trail(got: list[tuple[int, Any]], poses: list[tuple[int, Any]],
                 offset_ns: int) -> None:
    """A robot's ``/rN/path``: its map-frame estimates, a point per 5 cm of travel, sent once
    per second of its (mapped) stamps, each message holding every point so far."""
    expected: list[tuple[int, list[tuple[int, Pose2D]]]] = []
    trail: list[tuple[int, Pose2D]] = []
    sent: int | None = None
    for recv, msg in poses:
        if msg.frame != "map":
            continue
        ns = msg.stamp_ns + offset_ns
        if not trail or math.hypot(msg.pose.x_m - trail[-1][1].x_m,
                                   msg.pose.y_m - trail[-1][1].y_m) >= 0.05:
            trail.append((ns, msg.pose))
        if sent is None or not 0 <= ns - sent < 1_000_000_000:
            sent = ns
            expected.append((recv, list(trail[-5000:])))
    assert len(got) == len(expected)
    for (t, ros), (recv, points) in zip(got, expected, strict=True):
        assert t == recv
        assert _get(_get(ros, "header"), "frame_id") == "map"
        ros_poses = _get(ros, "poses")
        assert len(ros_poses) == len(points)
        for rp, (ns, pose) in zip(ros_poses, points, strict=True):
            assert _ns(_get(_get(rp, "header"), "stamp")) == ns
            assert _same_pose(_pose_of(_get(rp, "pose")), pose)


def _check_all(decoded: list[tuple[str, int, Any]], recording: Path,
               fleet: str = FLEET) -> dict[str, int]:
    """Every decoded bag message against the source recording, field by field.

    Works on any recording: the robots and kinds are those of the source. Returns how many
    poses were checked through the tf tree, per robot.
    """
    src = _source(recording)
    offsets = _offsets(src)
    by_topic: dict[str, list[tuple[int, Any]]] = {}
    for topic, t, msg in decoded:
        by_topic.setdefault(topic, []).append((t, msg))
    robots = sorted({k.split("/")[3] for k in src if len(k.split("/")) == 5
                     and k.split("/")[4] in ("odom", "pose", "status")})
    assert robots, "the recording has no robot"

    def pairs(key: str, topic: str) -> list[tuple[tuple[int, Any], tuple[int, Any]]]:
        ours = src.get(key, [])
        got = by_topic.get(topic, [])
        assert len(got) == len(ours), (topic, len(got), len(ours))
        for (t, ros), (recv, msg) in zip(got, ours, strict=True):
            assert t == recv, topic
            source = key.split("/")[3]
            assert _ns(_get(_get(ros, "header"), "stamp")) == msg.stamp_ns + offsets[source]
        return list(zip(got, ours, strict=True))

    for robot in robots:
        for (_t, ros), (_recv, ours) in pairs(robot_key(fleet, robot, "odom"),
                                             f"/{robot}/odom"):
            assert _get(_get(ros, "header"), "frame_id") == f"{robot}/odom"
            assert _get(ros, "child_frame_id") == f"{robot}/base_link"
            assert _same_pose(_pose_of(_get(_get(ros, "pose"), "pose")), ours.pose)
            twist = _get(_get(ros, "twist"), "twist")
            assert _get(_get(twist, "linear"), "x") == ours.twist.v_mps
            assert _get(_get(twist, "angular"), "z") == ours.twist.omega_radps
        for (_t, ros), (_recv, ours) in pairs(robot_key(fleet, robot, "pose"),
                                             f"/{robot}/pose"):
            frame = "map" if ours.frame == "map" else f"{robot}/odom"
            assert _get(_get(ros, "header"), "frame_id") == frame
            assert _same_pose(_pose_of(_get(ros, "pose")), ours.pose)
        _check_trail(by_topic.get(f"/{robot}/path", []),
                     src.get(robot_key(fleet, robot, "pose"), []), offsets[robot])
        for (_t, ros), (_recv, ours) in pairs(robot_key(fleet, robot, "scan"),
                                             f"/{robot}/scan"):
            assert _get(_get(ros, "header"), "frame_id") == f"{robot}/base_link"
            assert _get(ros, "angle_min") == _f32(ours.angle_min_rad)
            assert _get(ros, "angle_increment") == _f32(ours.angle_increment_rad)
            assert _get(ros, "scan_time") == _f32(ours.scan_time_s)
            ranges = list(_get(ros, "ranges"))
            assert len(ranges) == len(ours.ranges_m)
            for r, o in zip(ranges, ours.ranges_m, strict=True):
                assert (r == math.inf) if o == 0.0 else r == pytest.approx(o, abs=1e-6)
        for (_t, ros), (_recv, ours) in pairs(robot_key(fleet, robot, "camera"),
                                             f"/{robot}/camera/image_raw/compressed"):
            assert _get(_get(ros, "header"), "frame_id") == f"{robot}/camera"
            assert _get(ros, "format") == "jpeg"
            assert bytes(_get(ros, "data")) == ours.data
        statuses = src.get(robot_key(fleet, robot, "status"), [])
        got = [(t, m) for t, m in by_topic.get("/diagnostics", [])
               if _get(_get(m, "status")[0], "hardware_id") == robot]
        assert len(got) == len(statuses)
        for (t, ros), (recv, ours) in zip(got, statuses, strict=True):
            assert t == recv
            assert _ns(_get(_get(ros, "header"), "stamp")) == ours.stamp_ns + offsets[robot]
            status = _get(ros, "status")[0]
            assert _get(status, "name") == f"convoy/{robot}"
            level = {"READY": 0, "RUNNING": 0, "BOOT": 1, "DEGRADED": 1, "HOLD": 1,
                     "ESTOP": 2, "FAULT": 2}[ours.state.value]
            assert _get(status, "level") == level
            assert _get(status, "message").startswith(ours.state.value)
            values = [(_get(kv, "key"), _get(kv, "value")) for kv in _get(status, "values")]
            assert values == status_values(ours)
            assert float(dict(values)["x_m"]) == ours.pose.x_m
    for (_t, ros), (_recv, ours) in pairs(fleet_key(fleet, "map"), "/map"):
        assert _get(_get(ros, "header"), "frame_id") == "map"
        info = _get(ros, "info")
        assert (_get(info, "width"), _get(info, "height")) == (ours.width, ours.height)
        assert _get(info, "resolution") == _f32(ours.resolution_m)
        origin = _get(_get(info, "origin"), "position")
        assert (_get(origin, "x"), _get(origin, "y")) == (ours.origin_x_m, ours.origin_y_m)
        assert [int(v) for v in _get(ros, "data")] == list(struct.unpack(f"{len(ours.cells)}b",
                                                                         ours.cells))
    for (_t, ros), (_recv, ours) in pairs(fleet_key(fleet, "plan"), "/plan"):
        ros_poses = _get(ros, "poses")
        assert len(ros_poses) == len(ours.poses)
        for rp, op in zip(ros_poses, ours.poses, strict=True):
            assert _get(_get(rp, "header"), "frame_id") == "map"
            assert _same_pose(_pose_of(_get(rp, "pose")), op)
    corrections = {(k.split("/")[3], m.stamp_ns + offsets["correction"]): m
                   for k, items in src.items() if k.endswith("/correction") for _r, m in items}
    corrected = set()
    for _t, tf in by_topic.get("/tf", []):
        for tr in _get(tf, "transforms"):
            robot = _get(tr, "child_frame_id").split("/")[0]
            found = corrections.get((robot, _ns(_get(_get(tr, "header"), "stamp"))))
            if found is not None and _get(_get(tr, "header"), "frame_id") == "map":
                x = _get(_get(tr, "transform"), "translation")
                assert _same_pose(Pose2D(x_m=_get(x, "x"), y_m=_get(x, "y"), yaw_rad=_yaw(
                    _get(_get(tr, "transform"), "rotation"))), found.map_from_odom)
                corrected.add((robot, _ns(_get(_get(tr, "header"), "stamp"))))
    assert corrected == set(corrections)
    # tf: map → rN/odom → rN/base_link; through the tree, exactly the robot's pose estimate.
    odom_to_base: dict[str, Pose2D] = {}
    pending: dict[tuple[str, int], Pose2D] = {}
    through_tree = dict.fromkeys(robots, 0)
    for topic, _t, msg in decoded:
        if topic == "/tf":
            for tr in _get(msg, "transforms"):
                parent, child = _get(_get(tr, "header"), "frame_id"), _get(tr, "child_frame_id")
                robot = child.split("/")[0]
                x = _get(_get(tr, "transform"), "translation")
                pose = Pose2D(x_m=_get(x, "x"), y_m=_get(x, "y"),
                              yaw_rad=_yaw(_get(_get(tr, "transform"), "rotation")))
                if (parent, child) == (f"{robot}/odom", f"{robot}/base_link"):
                    odom_to_base[robot] = pose
                else:
                    assert (parent, child) == ("map", f"{robot}/odom"), (parent, child)
                    stamp = _ns(_get(_get(tr, "header"), "stamp"))
                    if robot in odom_to_base:  # (a correction may come before any odometry)
                        pending[(robot, stamp)] = compose(pose, odom_to_base[robot])
        elif topic.endswith("/pose"):
            robot = topic.split("/")[1]
            key = (robot, _ns(_get(_get(msg, "header"), "stamp")))
            if key in pending:
                assert _same_pose(pending.pop(key), _pose_of(_get(msg, "pose")), tol=1e-6)
                through_tree[robot] += 1
    return through_tree


def _check_synthetic(decoded: list[tuple[str, int, Any]], recording: Path) -> None:
    through_tree = _check_all(decoded, recording)
    # Every pose goes through the tree (each has an odometry 1 ns before it).
    assert through_tree == {"r1": 20, "r2": 20}
    counts: dict[str, int] = {}
    for topic, _t, _msg in decoded:
        counts[topic] = counts.get(topic, 0) + 1
    assert counts == {"/tf": 81, "/r1/odom": 20, "/r2/odom": 20, "/r1/pose": 20, "/r2/pose": 20,
                      "/diagnostics": 40, "/r1/scan": 20, "/r2/camera/image_raw/compressed": 4,
                      "/map": 2, "/plan": 2, "/r1/path": 2, "/r2/path": 2}
    # Sent at the first pose and at the first one 1 s later (the 12th: the robot's stamps jitter
    # by -1 ms at the 11th); the robot moves 0.1 m per pose, so each pose is a point.
    paths = [m for topic, _t, m in decoded if topic == "/r1/path"]
    assert [len(_get(m, "poses")) for m in paths] == [1, 12]


def test_metadata_and_schemas(exported: tuple[Path, Path, Any]) -> None:
    _recording, bag, stats = exported
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["storage_identifier"] == "mcap"
    assert meta["version"] == 9
    # rosbag2 reads custom_data as a map of strings (a null does not convert).
    custom = meta["custom_data"]
    assert custom["convoy.format"] == "convoy-ros2-bag-v1"
    assert custom["convoy.source"] == "run.mcap" and custom["convoy.stamps"] == "mapped"
    assert json.loads(custom["convoy.clock_offsets_ns"]) == stats.offsets_ns
    assert all(isinstance(v, str) for v in custom.values())
    topics = {t["topic_metadata"]["name"]: t for t in meta["topics_with_message_count"]}
    assert set(topics) == {"/tf", "/r1/odom", "/r2/odom", "/r1/pose", "/r2/pose", "/r1/scan",
                           "/r2/camera/image_raw/compressed", "/map", "/plan", "/diagnostics",
                           "/r1/path", "/r2/path"}
    for topic in topics.values():
        assert topic["topic_metadata"]["serialization_format"] == "cdr"
        assert topic["topic_metadata"]["type_description_hash"].startswith("RIHS01_")
    assert topics["/r1/odom"]["topic_metadata"]["type"] == "nav_msgs/msg/Odometry"
    # Offered QoS (ros2 bag play republishes with it): the map transient local as map_server's,
    # so a transient-local map subscriber (RViz, Nav2) matches; scans best effort.
    [map_qos] = topics["/map"]["topic_metadata"]["offered_qos_profiles"]
    assert (map_qos["durability"], map_qos["reliability"], map_qos["depth"]) == (
        "transient_local", "reliable", 1)
    [scan_qos] = topics["/r1/scan"]["topic_metadata"]["offered_qos_profiles"]
    assert (scan_qos["durability"], scan_qos["reliability"], scan_qos["depth"]) == (
        "volatile", "best_effort", 5)
    assert sum(t["message_count"] for t in topics.values()) == stats.messages
    from mcap.reader import make_reader

    [mcap_file] = list(bag.glob("*.mcap"))
    with mcap_file.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
    assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
    assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
    assert (meta["compression_format"], meta["compression_mode"]) == ("", "")
    # The clock offset plus the smallest latency (each robot's payloads arrive a few µs apart).
    for robot, offset in CLOCK_OFFSET_NS.items():
        assert abs(stats.offsets_ns[robot] - (offset + LATENCY_NS)) < 10_000
    # The mapper's clock is mapped on its own, not as r1's.
    assert stats.offsets_ns["correction"] == 50_000 - MAPPER_CLOCK_NS


@pytest.mark.parametrize("store", ["ros2_humble", "ros2_jazzy"])
def test_rosbags_anyreader_reads_every_message(exported: tuple[Path, Path, Any],
                                               store: str) -> None:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    recording, bag, stats = exported
    decoded = []
    with AnyReader([bag], default_typestore=get_typestore(Stores(store))) as reader:
        for conn, t, raw in reader.messages():
            decoded.append((conn.topic, t, reader.deserialize(raw, conn.msgtype)))
    assert len(decoded) == stats.messages
    _check_synthetic(decoded, recording)


def test_mcap_ros2_decoder_reads_every_message(exported: tuple[Path, Path, Any]) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    recording, bag, stats = exported
    [mcap_file] = list(bag.glob("*.mcap"))
    decoded = []
    with mcap_file.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, channel, message, ros in reader.iter_decoded_messages(log_time_order=True):
            decoded.append((channel.topic, message.log_time, ros))
    assert len(decoded) == stats.messages
    _check_synthetic(decoded, recording)


def test_robot_stamps_are_kept_raw_on_request(tmp_path: Path) -> None:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    recording = tmp_path / "run.mcap"
    _synthetic_recording(recording)
    export_ros2(recording, tmp_path / "bag", stamps="robot")
    src = {m.log_time_ns: decode(m.payload, Odometry) for m in read_recording(recording)
           if m.key == robot_key(FLEET, "r2", "odom")}
    with AnyReader([tmp_path / "bag"],
                   default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        conns = [c for c in reader.connections if c.topic == "/r2/odom"]
        got = [(t, reader.deserialize(raw, c.msgtype)) for c, t, raw in reader.messages(conns)]
    assert len(got) == len(src) == 20
    for t, msg in got:
        assert _ns(_get(_get(msg, "header"), "stamp")) == src[t].stamp_ns


def test_export_errors_name_the_problem(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="does not exist"):
        export_ros2(tmp_path / "missing.mcap", tmp_path / "bag")
    recording = tmp_path / "run.mcap"
    _synthetic_recording(recording)
    (tmp_path / "taken").mkdir()
    with pytest.raises(RecordingError, match="exists already"):
        export_ros2(recording, tmp_path / "taken")
    only_cmd = tmp_path / "cmd.mcap"
    rec = McapRecorder(only_cmd, fleet=FLEET)
    rec.add(robot_key(FLEET, "r1", "cmd"), b"{}", T0)
    rec.close()
    with pytest.raises(RecordingError, match="nothing to write"):
        export_ros2(only_cmd, tmp_path / "bag2")
    assert not (tmp_path / "bag2").exists()


def test_cli_export_ros2(tmp_path: Path) -> None:
    recording = tmp_path / "run.mcap"
    _synthetic_recording(recording)
    runner = CliRunner()
    result = runner.invoke(app, ["export", "ros2", str(recording), str(tmp_path / "bag")])
    assert result.exit_code == 0, result.output
    assert "/r1/odom" in result.output and "metadata.yaml" in result.output
    assert (tmp_path / "bag" / "metadata.yaml").is_file()
    again = runner.invoke(app, ["export", "ros2", str(recording), str(tmp_path / "bag")])
    assert again.exit_code == 2
    assert "exists already" in again.output
    bad = runner.invoke(app, ["export", "ros2", str(recording), str(tmp_path / "b2"),
                              "--distro", "noetic"])
    assert bad.exit_code == 2 and "noetic" in bad.output


def test_cli_record_checks_its_arguments_before_connecting(tmp_path: Path) -> None:
    runner = CliRunner()
    none = runner.invoke(app, ["record", "--connect", "tcp/127.0.0.1:1"])
    assert none.exit_code == 2 and "--ros2 FOLDER" in none.output
    (tmp_path / "taken").mkdir()
    taken = runner.invoke(app, ["record", "--ros2", str(tmp_path / "taken"),
                                "--connect", "tcp/127.0.0.1:1"])
    assert taken.exit_code == 2 and "exists already" in taken.output


def test_a_mapper_correction_replaces_the_pose_derived_map_to_odom() -> None:
    from convoy_runtime.tools.operator.ros2.convert import Ros2Converter, typestore_for
    from protocols.messages import MapCorrection

    conv = Ros2Converter(typestore_for("jazzy"), stamps="robot")
    odom = Odometry(pose=Pose2D(x_m=1.0), stamp_ns=T0, sender="r0")
    pose = PoseEstimate(pose=Pose2D(x_m=3.0, y_m=1.0), stamp_ns=T0 + 1, sender="r0")

    def map_to_odom(msgs: list[Any]) -> list[Pose2D]:
        out = []
        for m in msgs:
            if m.topic == "/tf":
                for tr in m.msg.transforms:
                    if tr.header.frame_id == "map":
                        assert tr.child_frame_id == "r0/odom"
                        x = tr.transform.translation
                        out.append(Pose2D(x_m=x.x, y_m=x.y,
                                          yaw_rad=_yaw(tr.transform.rotation)))
        return out

    conv.convert_message(odom, "r0", T0, source="r0")
    [derived] = map_to_odom(conv.convert_message(pose, "r0", T0, source="r0"))
    assert _same_pose(derived, Pose2D(x_m=2.0, y_m=1.0))
    correction = MapCorrection(map_from_odom=Pose2D(x_m=0.5, yaw_rad=0.2), stamp_ns=T0 + 2,
                               sender="offboard")
    [corrected] = map_to_odom(conv.convert_message(correction, "r0", T0, source="r0"))
    assert _same_pose(corrected, correction.map_from_odom)
    # From now on the mapper's transform is the only map → odom of r0.
    assert map_to_odom(conv.convert_message(pose, "r0", T0, source="r0")) == []


def _poses_with_odometry(recording: Path, robots: list[str]) -> dict[str, int]:
    """Per robot, the map-frame poses received while its latest odometry was within 200 ms of
    the pose's stamp (and no map correction came): the poses that map → odom is derived from."""
    latest: dict[str, int] = {}
    corrected: set[str] = set()
    counts = dict.fromkeys(robots, 0)
    for m in read_recording(recording):
        robot = m.key.split("/")[3]
        if m.kind == "odom":
            latest[robot] = decode(m.payload, Odometry).stamp_ns
        elif m.kind == "correction":
            corrected.add(robot)
        elif m.kind == "pose" and robot in counts:
            pose = decode(m.payload, PoseEstimate)
            if (pose.frame == "map" and robot in latest and robot not in corrected
                    and abs(pose.stamp_ns - latest[robot]) <= 200_000_000):
                counts[robot] += 1
    return counts


def _read_both(bag: Path) -> tuple[list[tuple[str, int, Any]], list[tuple[str, int, Any]]]:
    """Every message of ``bag`` decoded by rosbags (Jazzy type store) and by mcap-ros2."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        by_rosbags = [(c.topic, t, reader.deserialize(raw, c.msgtype))
                      for c, t, raw in reader.messages()]
    [mcap_file] = list(bag.glob("*.mcap"))
    with mcap_file.open("rb") as f:
        by_mcap = [(ch.topic, m.log_time, ros) for _s, ch, m, ros in make_reader(
            f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(log_time_order=True)]
    return by_rosbags, by_mcap


@pytest.mark.integration
@pytest.mark.timeout(150)
def test_a_recorded_demo_run_exports_and_reads_back(tmp_path_factory: pytest.TempPathFactory,
                                                    tmp_path: Path) -> None:
    """The shared demo run (3 robots, recorded by ``convoy record``) through both readers."""
    from tests.operator_run import ROBOTS, shared_live_run

    run = shared_live_run(Path(tmp_path_factory.getbasetemp()) / "operator-run")
    assert run.record_rc == 0, run.record_stdout
    recorded = {m.key for m in read_recording(run.mcap)}
    assert {robot_key("demo", r, "pose") for r in ROBOTS} <= recorded, (
        "the shared demo run recorded no pose of some robot (its agents did not start within "
        f"the demo's duration?): {sorted(recorded)}")
    stats = export_ros2(run.mcap, tmp_path / "bag")
    assert {f"/{r}/{t}" for r in ROBOTS for t in ("odom", "pose")} <= set(stats.per_topic)
    for decoded in _read_both(tmp_path / "bag"):
        assert len(decoded) == stats.messages
        through_tree = _check_all(decoded, run.mcap, fleet="demo")
        assert through_tree == _poses_with_odometry(run.mcap, ROBOTS)
        assert all(through_tree[r] > 0 for r in ROBOTS), through_tree


@pytest.mark.integration
@pytest.mark.timeout(120)
def test_cli_record_ros2_writes_a_bag_of_a_live_fleet(tmp_path: Path,
                                                      router: RouterProcess) -> None:
    """``convoy record --ros2 OUT`` against a router with a publishing robot."""
    import subprocess
    import sys
    import threading
    from time import time_ns

    from convoy_runtime.engine.bus.zenoh_bus import ZenohBus
    from tests.conftest import REPO_ROOT, subprocess_env, zenoh_settings

    bus = ZenohBus(zenoh_settings(router), node_id="r1")
    stop = threading.Event()

    def publish() -> None:
        i = 0
        while not stop.wait(0.05):
            odom = Odometry(pose=Pose2D(x_m=0.01 * i), stamp_ns=time_ns() - 10**9, seq=i,
                            sender="r1")
            bus.publish(robot_key("demo", "r1", "odom"), odom)
            i += 1

    thread = threading.Thread(target=publish, daemon=True)
    thread.start()
    try:
        done = subprocess.run(
            [sys.executable, "-m", "convoy_runtime.cli", "record", "--ros2",
             str(tmp_path / "bag"), "--duration", "2", "--connect", router.endpoint],
            capture_output=True, text=True, timeout=60, env=subprocess_env(), cwd=REPO_ROOT,
            stdin=subprocess.DEVNULL, check=False)
    finally:
        stop.set()
        thread.join(timeout=5)
        bus.close()
    assert done.returncode == 0, done.stdout + done.stderr
    assert "/r1/odom" in done.stdout and "metadata.yaml" in done.stdout
    by_rosbags, by_mcap = _read_both(tmp_path / "bag")
    for decoded in (by_rosbags, by_mcap):
        odoms = [m for topic, _t, m in decoded if topic == "/r1/odom"]
        assert len(odoms) >= 10
        xs = [_get(_get(_get(_get(m, "pose"), "pose"), "position"), "x") for m in odoms]
        assert xs == sorted(xs) and xs[0] >= 0.0
    # No MCAP file was asked for: none is left behind next to the bag.
    assert sorted(p.name for p in tmp_path.iterdir() if p.suffix == ".mcap") == []


@pytest.mark.integration
@pytest.mark.timeout(120)
def test_cli_record_ros2_keeps_the_recording_when_no_bag_can_be_written(
        tmp_path: Path, router: RouterProcess) -> None:
    """Only keys without a ROS 2 counterpart were published: the bag fails, the data stays."""
    import subprocess
    import sys
    import threading

    from convoy_runtime.engine.bus.zenoh_bus import ZenohBus
    from protocols.keys import sim_truth_key
    from protocols.messages import GroundTruth
    from tests.conftest import REPO_ROOT, subprocess_env, zenoh_settings

    bus = ZenohBus(zenoh_settings(router), node_id="world")
    stop = threading.Event()

    def publish() -> None:
        while not stop.wait(0.05):
            bus.publish(sim_truth_key("demo", "r1"), GroundTruth(robot_id="r1", pose=Pose2D()))

    thread = threading.Thread(target=publish, daemon=True)
    thread.start()
    try:
        done = subprocess.run(
            [sys.executable, "-m", "convoy_runtime.cli", "record", "--ros2",
             str(tmp_path / "bag"), "--duration", "1.5", "--connect", router.endpoint],
            capture_output=True, text=True, timeout=60, env=subprocess_env(), cwd=REPO_ROOT,
            stdin=subprocess.DEVNULL, check=False)
    finally:
        stop.set()
        thread.join(timeout=5)
        bus.close()
    assert done.returncode == 2, done.stdout + done.stderr
    assert "nothing to write into a ROS 2 bag" in done.stderr.replace("\n", " ")
    kept = tmp_path / "bag.mcap"
    assert f"kept in {kept}" in done.stdout.replace("\n", "")
    assert not (tmp_path / "bag").exists()
    assert {m.kind for m in read_recording(kept)} >= {"truth"}
