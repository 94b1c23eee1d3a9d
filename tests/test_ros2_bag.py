"""``convoy export ros2`` / ``convoy record --ros2``: a recording as a rosbag2 folder, read back
with two third-party readers (``rosbags``' AnyReader with the Humble and Jazzy type stores,
``mcap-ros2-support``'s decoder) and compared value by value with the source recording."""

from __future__ import annotations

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
from convoy_runtime.operator import RecordingError
from convoy_runtime.operator.record import McapRecorder, read_recording
from convoy_runtime.operator.ros2.bag import export_ros2
from convoy_runtime.operator.ros2.convert import compose, invert, status_values
from protocols.codec import decode, encode
from protocols.keys import fleet_key, robot_key
from protocols.messages import (
    MESSAGE_BY_KIND,
    CameraFrame,
    LaserScan,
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

FLEET = "lab"
T0 = 1_700_000_000_000_000_000
#: Each robot's clock runs this far from the recorder's (r2's by -3.5 s: NTP-less Pis).
CLOCK_OFFSET_NS = {"r1": 200_000_000, "r2": -3_500_000_000}
LATENCY_NS = 2_000_000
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
            for key, msg in msgs:
                rec.add(key, encode(msg), recv + j * 1000)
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
        # convoy/@v1/<fleet>/<robot>/<subject> → the robot; convoy/@v1/<fleet>/map → "map".
        source = key.split("/")[3]
        for recv, msg in items:
            offsets[source] = min(offsets.get(source, recv - msg.stamp_ns), recv - msg.stamp_ns)
    return offsets


def _ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _get(obj: Any, name: str) -> Any:
    return obj[name] if isinstance(obj, dict) else getattr(obj, name)


def _yaw(q: Any) -> float:
    return 2.0 * math.atan2(_get(q, "z"), _get(q, "w"))


def _f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def _check_all(decoded: list[tuple[str, int, Any]], recording: Path) -> None:
    """Every decoded bag message against the source recording, field by field."""
    src = _source(recording)
    offsets = _offsets(src)
    by_topic: dict[str, list[tuple[int, Any]]] = {}
    for topic, t, msg in decoded:
        by_topic.setdefault(topic, []).append((t, msg))
    tf_seen: dict[tuple[str, str], int] = {}
    for robot in ("r1", "r2"):
        odoms = [m for _, m in src[robot_key(FLEET, robot, "odom")]]
        got = by_topic[f"/{robot}/odom"]
        assert len(got) == len(odoms) == 20
        for (t, ros), (recv, ours) in zip(got, src[robot_key(FLEET, robot, "odom")],
                                          strict=True):
            assert t == recv
            header = _get(ros, "header")
            assert _get(header, "frame_id") == f"{robot}/odom"
            assert _get(ros, "child_frame_id") == f"{robot}/base_link"
            # The robot's own stamp, moved onto the recorder's clock by its measured offset.
            assert _ns(_get(header, "stamp")) == ours.stamp_ns + offsets[robot]
            pose = _get(_get(ros, "pose"), "pose")
            assert _get(_get(pose, "position"), "x") == pytest.approx(ours.pose.x_m, abs=1e-12)
            assert _get(_get(pose, "position"), "y") == pytest.approx(ours.pose.y_m, abs=1e-12)
            assert math.remainder(_yaw(_get(pose, "orientation")) - ours.pose.yaw_rad,
                                  math.tau) == pytest.approx(0.0, abs=1e-12)
            twist = _get(_get(ros, "twist"), "twist")
            assert _get(_get(twist, "linear"), "x") == ours.twist.v_mps
            assert _get(_get(twist, "angular"), "z") == ours.twist.omega_radps
        poses = src[robot_key(FLEET, robot, "pose")]
        got = by_topic[f"/{robot}/pose"]
        assert len(got) == len(poses)
        for (t, ros), (recv, ours) in zip(got, poses, strict=True):
            assert t == recv
            assert _get(_get(ros, "header"), "frame_id") == "map"
            assert _ns(_get(_get(ros, "header"), "stamp")) == ours.stamp_ns + offsets[robot]
            p = _get(_get(ros, "pose"), "position")
            assert (_get(p, "x"), _get(p, "y")) == pytest.approx((ours.pose.x_m, ours.pose.y_m))
        statuses = src[robot_key(FLEET, robot, "status")]
        got = [(t, m) for t, m in by_topic["/diagnostics"]
               if _get(_get(m, "status")[0], "hardware_id") == robot]
        assert len(got) == len(statuses)
        for (t, ros), (recv, ours) in zip(got, statuses, strict=True):
            assert t == recv
            status = _get(ros, "status")[0]
            assert _get(status, "name") == f"convoy/{robot}"
            assert _get(status, "level") == (0 if ours.state is RobotState.RUNNING else 1)
            assert _get(status, "message").startswith(ours.state.value)
            values = [(_get(kv, "key"), _get(kv, "value")) for kv in _get(status, "values")]
            assert values == status_values(ours)
            assert float(dict(values)["x_m"]) == ours.pose.x_m
    scans = src[robot_key(FLEET, "r1", "scan")]
    got = by_topic["/r1/scan"]
    assert len(got) == len(scans) == 20 and "/r2/scan" not in by_topic
    for (t, ros), (recv, ours) in zip(got, scans, strict=True):
        assert t == recv
        assert _get(_get(ros, "header"), "frame_id") == "r1/base_link"
        assert _get(ros, "angle_min") == _f32(ours.angle_min_rad)
        assert _get(ros, "angle_increment") == _f32(ours.angle_increment_rad)
        ranges = list(_get(ros, "ranges"))
        assert len(ranges) == len(ours.ranges_m)
        for r, o in zip(ranges, ours.ranges_m, strict=True):
            assert (r == math.inf) if o == 0.0 else r == pytest.approx(o, abs=1e-6)
    frames = src[robot_key(FLEET, "r2", "camera")]
    got = by_topic["/r2/camera/image_raw/compressed"]
    assert len(got) == len(frames) == 4
    for (t, ros), (recv, ours) in zip(got, frames, strict=True):
        assert t == recv
        assert _get(_get(ros, "header"), "frame_id") == "r2/camera"
        assert _get(ros, "format") == "jpeg"
        assert bytes(_get(ros, "data")) == ours.data
    grids = src[fleet_key(FLEET, "map")]
    got = by_topic["/map"]
    assert len(got) == len(grids) == 2
    for (t, ros), (recv, ours) in zip(got, grids, strict=True):
        assert t == recv
        info = _get(ros, "info")
        assert (_get(info, "width"), _get(info, "height")) == (ours.width, ours.height)
        assert _get(info, "resolution") == _f32(ours.resolution_m)
        origin = _get(_get(info, "origin"), "position")
        assert (_get(origin, "x"), _get(origin, "y")) == (ours.origin_x_m, ours.origin_y_m)
        assert [int(v) for v in _get(ros, "data")] == list(struct.unpack(f"{len(ours.cells)}b",
                                                                         ours.cells))
        assert _ns(_get(_get(ros, "header"), "stamp")) == ours.stamp_ns + offsets["map"]
    plans = src[fleet_key(FLEET, "plan")]
    got = by_topic["/plan"]
    assert len(got) == len(plans)
    for (_t, ros), (_recv, ours) in zip(got, plans, strict=True):
        ros_poses = _get(ros, "poses")
        assert len(ros_poses) == len(ours.poses)
        for rp, op in zip(ros_poses, ours.poses, strict=True):
            p = _get(_get(rp, "pose"), "position")
            assert (_get(p, "x"), _get(p, "y")) == (op.x_m, op.y_m)
            assert _yaw(_get(_get(rp, "pose"), "orientation")) == pytest.approx(op.yaw_rad)
    # tf: map → rN/odom → rN/base_link, and through the tree the robot's own pose estimate.
    latest: dict[str, Any] = {}
    for _t, tf in by_topic["/tf"]:
        for tr in _get(tf, "transforms"):
            parent, child = _get(_get(tr, "header"), "frame_id"), _get(tr, "child_frame_id")
            tf_seen[(parent, child)] = tf_seen.get((parent, child), 0) + 1
            x = _get(_get(tr, "transform"), "translation")
            pose = Pose2D(x_m=_get(x, "x"), y_m=_get(x, "y"),
                          yaw_rad=_yaw(_get(_get(tr, "transform"), "rotation")))
            latest[child] = pose
            if parent == "map":
                robot = child.split("/")[0]
                through = compose(pose, latest[f"{robot}/base_link"])
                est = [m for _, m in src[robot_key(FLEET, robot, "pose")]]
                assert any(math.hypot(through.x_m - e.pose.x_m, through.y_m - e.pose.y_m) < 1e-9
                           for e in est)
    assert set(tf_seen) == {("map", "r1/odom"), ("r1/odom", "r1/base_link"),
                            ("map", "r2/odom"), ("r2/odom", "r2/base_link")}


def test_metadata_and_schemas(exported: tuple[Path, Path, Any]) -> None:
    _recording, bag, stats = exported
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["storage_identifier"] == "mcap"
    assert meta["version"] == 9
    topics = {t["topic_metadata"]["name"]: t for t in meta["topics_with_message_count"]}
    assert set(topics) == {"/tf", "/r1/odom", "/r2/odom", "/r1/pose", "/r2/pose", "/r1/scan",
                           "/r2/camera/image_raw/compressed", "/map", "/plan", "/diagnostics"}
    for topic in topics.values():
        assert topic["topic_metadata"]["serialization_format"] == "cdr"
        assert topic["topic_metadata"]["type_description_hash"].startswith("RIHS01_")
    assert topics["/r1/odom"]["topic_metadata"]["type"] == "nav_msgs/msg/Odometry"
    assert sum(t["message_count"] for t in topics.values()) == stats.messages
    from mcap.reader import make_reader

    [mcap_file] = list(bag.glob("*.mcap"))
    with mcap_file.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
    assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
    # The clock offset plus the smallest latency (each robot's payloads arrive a few µs apart).
    for robot, offset in CLOCK_OFFSET_NS.items():
        assert abs(stats.offsets_ns[robot] - (offset + LATENCY_NS)) < 10_000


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
    _check_all(decoded, recording)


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
    _check_all(decoded, recording)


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


def test_inverse_and_compose_are_consistent() -> None:
    a = Pose2D(x_m=1.0, y_m=-2.0, yaw_rad=0.7)
    b = Pose2D(x_m=0.3, y_m=0.4, yaw_rad=-2.9)
    back = compose(compose(a, b), invert(b))
    assert (back.x_m, back.y_m, back.yaw_rad) == pytest.approx((a.x_m, a.y_m, a.yaw_rad))
