"""Every message type round-trips through the wire codecs; model validators hold."""

from __future__ import annotations

import json
import math
import struct

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError

from protocols import messages as m
from protocols.codec import decode, encode

pytestmark = pytest.mark.timeout(120)

# ------------------------------------------------------------------------------ strategies

# Every number anywhere in its physical range (protocols.messages), the limits included.
position = st.floats(-m.POSITION_LIMIT_M, m.POSITION_LIMIT_M)
angle = st.floats(-m.ANGLE_LIMIT_RAD, m.ANGLE_LIMIT_RAD)
speed = st.floats(-m.SPEED_LIMIT_MPS, m.SPEED_LIMIT_MPS)
yaw_rate = st.floats(-m.YAW_RATE_LIMIT_RADPS, m.YAW_RATE_LIMIT_RADPS)
duration = st.floats(-m.DURATION_LIMIT_S, m.DURATION_LIMIT_S)
gap = st.floats(-3 * m.POSITION_LIMIT_M, 3 * m.POSITION_LIMIT_M)
distance = st.floats(-m.DISTANCE_LIMIT_M, m.DISTANCE_LIMIT_M)
covariance = st.floats(-m.COVARIANCE_LIMIT, m.COVARIANCE_LIMIT)
laser_range = st.floats(0.0, 1000.0)
# Node ids are printable ASCII (so a binary header's one-byte length always fits).
node_id = st.text(alphabet=st.characters(min_codepoint=0x20, max_codepoint=0x7E), max_size=64)
binary_node_id = node_id
short_text = st.text(max_size=64)
robot_ids = st.from_regex(r"[A-Za-z0-9_][A-Za-z0-9_-]{0,7}", fullmatch=True)


def header(sender: st.SearchStrategy[str] = node_id) -> dict[str, st.SearchStrategy[object]]:
    """Strategies for the common header of every payload."""
    return {
        "stamp_ns": st.integers(min_value=0, max_value=2**63 - 1),
        "seq": st.integers(min_value=0, max_value=2**32 - 1),
        "sender": sender,
    }


pose2d = st.builds(m.Pose2D, x_m=position, y_m=position, yaw_rad=angle)
twist2d = st.builds(m.Twist2D, v_mps=speed, omega_radps=yaw_rate)
goal = st.builds(
    m.Goal, name=st.text(min_size=1, max_size=64), x_m=position, y_m=position,
    tolerance_m=st.floats(min_value=1e-6, max_value=1000.0),
)


@st.composite
def topologies(draw: st.DrawFn) -> m.ConvoyTopology:
    """Valid topologies: unique robot ids split into disjoint columns."""
    robots = draw(st.lists(robot_ids, unique=True, max_size=12))
    n_columns = draw(st.integers(min_value=0, max_value=4))
    columns = []
    if n_columns:
        cuts = sorted(draw(st.lists(st.integers(0, len(robots)), min_size=n_columns - 1,
                                    max_size=n_columns - 1)))
        bounds = [0, *cuts, len(robots)]
        for i in range(n_columns):
            columns.append(m.Column(convoy_id=f"c{i}", robots=tuple(robots[bounds[i]:bounds[i + 1]])))
    modes = draw(st.dictionaries(st.sampled_from(robots), st.sampled_from(m.TopologyMode),
                                 max_size=len(robots))) if robots else {}
    pull_out = draw(st.dictionaries(st.sampled_from(robots), st.floats(-100.0, 100.0),
                                    max_size=len(robots))) if robots else {}
    return draw(st.builds(m.ConvoyTopology, version=st.integers(0, 2**40),
                          columns=st.just(tuple(columns)), modes=st.just(modes),
                          pull_out_m=st.just(pull_out), **header()))


@st.composite
def grids(draw: st.DrawFn) -> m.OccupancyGrid:
    """Small grids with any cell bytes (-1 unknown, 0..100, or anything else a byte holds)."""
    width = draw(st.integers(0, 40))
    height = draw(st.integers(0, 40))
    cells = draw(st.binary(min_size=width * height, max_size=width * height))
    return draw(st.builds(
        m.OccupancyGrid, resolution_m=st.floats(min_value=1e-3, max_value=100.0),
        width=st.just(width), height=st.just(height), origin_x_m=position, origin_y_m=position,
        cells=st.just(cells), **header(binary_node_id),
    ))


STRATEGIES: dict[type[m.Message], st.SearchStrategy[m.Message]] = {
    m.PoseEstimate: st.builds(
        m.PoseEstimate, pose=pose2d, twist=twist2d,
        covariance=st.tuples(*[covariance] * 9), frame=st.sampled_from(["map", "odom"]),
        reference=st.none() | st.builds(m.PathReference, pose=pose2d, twist=twist2d), **header(),
    ),
    m.Odometry: st.builds(m.Odometry, pose=pose2d, twist=twist2d, left_m=distance, right_m=distance,
                          **header()),
    m.LaserScan: st.builds(
        # Senders wrap angles to (-pi, pi]; the limit ±2π itself does not survive the f32 wire.
        m.LaserScan, angle_min_rad=st.floats(-math.pi, math.pi),
        angle_increment_rad=st.floats(-math.pi, math.pi),
        range_min_m=laser_range, range_max_m=laser_range, scan_time_s=st.floats(0.0, 10.0),
        ranges_m=st.lists(st.floats(min_value=0.0, max_value=80.0), max_size=800).map(tuple),
        odom_pose=pose2d, **header(binary_node_id),
    ),
    m.CameraFrame: st.builds(
        m.CameraFrame, width=st.integers(1, 8192), height=st.integers(1, 8192),
        data=st.binary(max_size=2048).map(lambda body: m.JPEG_SOI + body),
        **header(binary_node_id),
    ),
    m.VelocityCommand: st.builds(m.VelocityCommand, v_mps=speed, omega_radps=yaw_rate,
                                 ttl_ms=st.integers(1, 1000), **header()),
    m.Path: st.builds(m.Path, poses=st.lists(pose2d, max_size=20).map(tuple),
                      goal_name=short_text, **header()),
    m.GoalList: st.builds(m.GoalList, goals=st.lists(goal, max_size=8).map(tuple), **header()),
    m.GoalStatus: st.builds(m.GoalStatus, goal_name=short_text,
                            state=st.sampled_from(m.GoalState),
                            reason=st.text(max_size=256), **header()),
    m.MapSaveReply: st.builds(m.MapSaveReply, ok=st.booleans(), folder=st.text(max_size=4096),
                              reason=st.text(max_size=256), **header()),
    m.MapCorrection: st.builds(m.MapCorrection, map_from_odom=pose2d,
                               odom_stamp_ns=st.integers(0, 2**63 - 1), **header()),
    m.RobotStatus: st.builds(
        m.RobotStatus, robot_id=node_id, role=st.sampled_from(m.Role),
        state=st.sampled_from(m.RobotState), index=st.integers(-1, 256),
        predecessor=st.none() | node_id, convoy_id=short_text,
        topology_version=st.integers(0, 2**40),
        faults=st.lists(st.text(max_size=40), max_size=6).map(tuple),
        link_ages_s=st.dictionaries(st.text(max_size=16), duration, max_size=6),
        rejected=st.dictionaries(st.text(max_size=24), st.integers(0, 2**62), max_size=6),
        pose=pose2d, v_mps=speed, gap_m=st.none() | gap, controller=st.text(max_size=32),
        recoveries=st.integers(0, 2**40), course_s=st.none() | duration,
        **header(),
    ),
    m.ConvoyTopology: topologies(),
    m.TopologyRequest: st.builds(
        m.TopologyRequest, op=st.sampled_from(m.TopologyOp), robot=node_id,
        after=st.none() | node_id, clear=st.booleans(), convoy=short_text, behind=short_text,
        version=st.integers(0, 2**40), **header(),
    ),
    m.OccupancyGrid: grids(),
    m.OperatorCommand: st.builds(
        m.OperatorCommand, action=st.sampled_from(m.OperatorAction),
        targets=st.lists(node_id, max_size=5).map(tuple), reason=st.text(max_size=256),
        **header(),
    ),
    m.GroundTruth: st.builds(m.GroundTruth, robot_id=node_id, pose=pose2d, twist=twist2d,
                             sim_time_s=st.floats(0.0, m.DURATION_LIMIT_S), **header()),
    m.SimEvent: st.builds(
        m.SimEvent, kind=st.sampled_from(m.SimEventKind),
        robots=st.lists(node_id, max_size=8).map(tuple), x_m=position, y_m=position,
        sim_time_s=st.floats(0.0, m.DURATION_LIMIT_S), **header(),
    ),
    m.SimControl: st.builds(m.SimControl, action=st.sampled_from(m.SimAction),
                            robot_id=node_id, **header()),
}

JSON_TYPES = [t for t in m.MESSAGE_TYPES if t.ENCODING == "json"]
BINARY_TYPES = [t for t in m.MESSAGE_TYPES if t.ENCODING == "binary"]


def test_every_message_type_has_a_strategy() -> None:
    assert set(STRATEGIES) == set(m.MESSAGE_TYPES)
    assert set(BINARY_TYPES) == {m.LaserScan, m.OccupancyGrid, m.CameraFrame}


def test_kinds_are_unique_and_indexed() -> None:
    kinds = [t.KIND for t in m.MESSAGE_TYPES]
    assert len(set(kinds)) == len(kinds)
    assert all(m.MESSAGE_BY_KIND[t.KIND] is t for t in m.MESSAGE_TYPES)


# ------------------------------------------------------------------------------ round trips


@pytest.mark.parametrize("msg_type", JSON_TYPES, ids=lambda t: t.KIND)
@given(data=st.data())
def test_json_round_trip_is_exact(msg_type: type[m.Message], data: st.DataObject) -> None:
    msg = data.draw(STRATEGIES[msg_type])
    wire = encode(msg)
    assert decode(wire, msg_type) == msg
    # Any Zenoh tool can read it: plain UTF-8 JSON with the header fields.
    doc = json.loads(wire)
    assert doc["schema_version"] == m.SCHEMA_VERSION
    assert {"stamp_ns", "seq", "sender"} <= set(doc)


def _f32(x: float) -> float:
    return float(struct.unpack("<f", struct.pack("<f", x))[0])


def _close_f32(a: float, b: float) -> bool:
    # float32 keeps 24 significant bits; subnormals lose more, so allow an absolute floor too.
    return math.isclose(a, b, rel_tol=2**-23, abs_tol=1e-37)


@given(msg=STRATEGIES[m.LaserScan])
def test_scan_round_trip_up_to_quantisation(msg: m.LaserScan) -> None:
    once = decode(encode(msg), m.LaserScan)
    assert decode(encode(once), m.LaserScan) == once, "quantisation is not idempotent"
    assert (once.stamp_ns, once.seq, once.sender) == (msg.stamp_ns, msg.seq, msg.sender)
    assert once.schema_version == m.SCHEMA_VERSION
    for name in ("angle_min_rad", "angle_increment_rad", "range_min_m", "range_max_m",
                 "scan_time_s"):
        assert _close_f32(getattr(once, name), getattr(msg, name)), name
    for name in ("x_m", "y_m", "yaw_rad"):
        assert _close_f32(getattr(once.odom_pose, name), getattr(msg.odom_pose, name)), name
    assert len(once.ranges_m) == len(msg.ranges_m)
    for got, sent in zip(once.ranges_m, msg.ranges_m, strict=True):
        clipped = min(65.535, max(0.0, sent))
        assert abs(got - clipped) <= 0.0005 + 1e-9, (sent, got)


@given(msg=STRATEGIES[m.CameraFrame])
def test_camera_round_trip_is_exact(msg: m.CameraFrame) -> None:
    # The image bytes travel unchanged; only the header and a 9-byte body surround them.
    wire = encode(msg)
    assert decode(wire, m.CameraFrame) == msg
    assert wire.endswith(msg.data)
    assert len(wire) == 25 + len(msg.sender.encode()) + 9 + len(msg.data)


@given(msg=grids())
def test_grid_round_trip_up_to_quantisation(msg: m.OccupancyGrid) -> None:
    once = decode(encode(msg), m.OccupancyGrid)
    assert decode(encode(once), m.OccupancyGrid) == once
    assert once.cells == msg.cells
    assert (once.width, once.height) == (msg.width, msg.height)
    assert (once.origin_x_m, once.origin_y_m) == (msg.origin_x_m, msg.origin_y_m)
    assert once.resolution_m == _f32(msg.resolution_m)
    assert (once.stamp_ns, once.seq, once.sender) == (msg.stamp_ns, msg.seq, msg.sender)


def test_scan_ranges_are_millimetres_clipped_to_the_u16_range() -> None:
    scan = m.LaserScan(angle_min_rad=0.0, angle_increment_rad=0.01,
                       ranges_m=(0.0, 0.0004, 0.0006, 1.2344, 65.535, 100.0))
    got = decode(encode(scan), m.LaserScan).ranges_m
    assert got == (0.0, 0.0, 0.001, 1.234, 65.535, 65.535)


def _binary_message(msg_type: type[m.Message], **fields: object) -> m.Message | None:
    """A small valid scan, grid or camera frame with ``fields`` changed, or None if the model
    refuses them."""
    try:
        if msg_type is m.LaserScan:
            base: dict[str, object] = {"angle_min_rad": 0.0, "angle_increment_rad": 0.01,
                                       "ranges_m": (1.0,)}
            return m.LaserScan(**{**base, **fields})  # type: ignore[arg-type]
        if msg_type is m.CameraFrame:
            base = {"width": 2, "height": 2, "data": m.JPEG_SOI + b"\xff\xd9"}
            return m.CameraFrame(**{**base, **fields})  # type: ignore[arg-type]
        base = {"resolution_m": 0.05, "width": 1, "height": 1, "cells": b"\x00"}
        return m.OccupancyGrid(**{**base, **fields})  # type: ignore[arg-type]
    except ValidationError:
        return None


@pytest.mark.parametrize("msg_type", BINARY_TYPES, ids=lambda t: t.KIND)
def test_a_wide_sender_is_refused_by_the_model_or_carried(
    msg_type: type[m.Message],
) -> None:
    # A sender is up to 64 characters; 64 four-byte characters are 256 UTF-8 bytes, more
    # than the one-byte length field of the binary header holds. Either the model refuses
    # such a sender or the codec carries it; it must not fail inside struct.
    sender = "\U0001f916" * 64
    msg = _binary_message(msg_type, sender=sender)
    if msg is not None:
        assert decode(encode(msg), msg_type).sender == sender


@pytest.mark.parametrize("field", ["angle_min_rad", "scan_time_s", "range_max_m"])
def test_a_huge_scan_float_is_refused_by_the_model_or_encoded(field: str) -> None:
    # The f32 fields of the scan's binary form cannot hold a finite float64 above ~3.4e38.
    msg = _binary_message(m.LaserScan, **{field: 1e39})
    if msg is not None:
        encode(msg)


# ------------------------------------------------------------------------------ the header


@pytest.mark.parametrize("msg_type", m.MESSAGE_TYPES, ids=lambda t: t.KIND)
def test_every_payload_carries_the_header(msg_type: type[m.Message]) -> None:
    fields = msg_type.model_fields
    assert {"schema_version", "stamp_ns", "seq", "sender"} <= set(fields)
    assert fields["schema_version"].default == m.SCHEMA_VERSION


def test_header_defaults_and_bounds() -> None:
    before = m.now_ns()
    cmd = m.VelocityCommand(v_mps=0.1, omega_radps=0.0)
    assert before <= cmd.stamp_ns <= m.now_ns()
    assert (cmd.seq, cmd.sender, cmd.schema_version) == (0, "", 1)
    with pytest.raises(ValidationError):
        m.VelocityCommand(v_mps=0.1, omega_radps=0.0, seq=2**32)
    with pytest.raises(ValidationError):
        m.VelocityCommand(v_mps=0.1, omega_radps=0.0, stamp_ns=-1)
    with pytest.raises(ValidationError):
        m.VelocityCommand(v_mps=0.1, omega_radps=0.0, schema_version=2)  # type: ignore[arg-type]
    with pytest.raises(ValidationError):
        m.VelocityCommand(v_mps=0.1, omega_radps=0.0, sender="x" * 65)


def test_models_are_frozen_and_reject_unknown_fields() -> None:
    pose = m.PoseEstimate(pose=m.Pose2D())
    with pytest.raises(ValidationError):
        pose.seq = 3
    with pytest.raises(ValidationError, match="extra"):
        m.PoseEstimate(pose=m.Pose2D(), speed=1.0)  # type: ignore[call-arg]


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_floats_are_rejected(bad: float) -> None:
    with pytest.raises(ValidationError):
        m.Pose2D(x_m=bad)
    with pytest.raises(ValidationError):
        m.VelocityCommand(v_mps=bad, omega_radps=0.0)


def test_velocity_command_ttl_bounds() -> None:
    assert m.VelocityCommand(v_mps=0, omega_radps=0).ttl_ms == 300
    for bad in (0, 1001):
        with pytest.raises(ValidationError):
            m.VelocityCommand(v_mps=0, omega_radps=0, ttl_ms=bad)


# ------------------------------------------------------------------------------ topology


def test_a_robot_twice_in_one_column_is_rejected() -> None:
    with pytest.raises(ValidationError, match="twice"):
        m.Column(robots=("r0", "r1", "r0"))


def test_a_robot_in_two_columns_is_rejected() -> None:
    with pytest.raises(ValidationError, match="two columns"):
        m.ConvoyTopology(version=1, columns=(m.Column(convoy_id="a", robots=("r0", "r1")),
                                             m.Column(convoy_id="b", robots=("r2", "r1"))))


def test_predecessor_of_follows_the_column_order() -> None:
    topo = m.ConvoyTopology(version=3, columns=(
        m.Column(convoy_id="a", robots=("r0", "r1", "r2")),
        m.Column(convoy_id="b", robots=("r9", "r8")),
    ))
    assert topo.predecessor_of("r0") is None
    assert topo.predecessor_of("r1") == "r0"
    assert topo.predecessor_of("r2") == "r1"
    assert topo.predecessor_of("r9") is None
    assert topo.predecessor_of("r8") == "r9"
    assert topo.predecessor_of("ghost") is None
    found = topo.locate("r8")
    assert found is not None and found[0].convoy_id == "b" and found[1] == 1
    assert topo.locate("ghost") is None


def test_joining_and_leaving_robots_are_skipped() -> None:
    topo = m.ConvoyTopology(
        version=4, columns=(m.Column(robots=("r0", "r1", "r2", "r3", "r4")),),
        modes={"r1": m.TopologyMode.JOINING, "r2": m.TopologyMode.LEAVING},
    )
    assert topo.predecessor_of("r3") == "r0"
    assert topo.target_of("r3") == ("r0", 1)  # one joiner skipped: two time gaps
    assert topo.predecessor_of("r4") == "r3"
    assert topo.predecessor_of("r1") == "r0"
    assert topo.mode_of("r0") is m.TopologyMode.LEADING
    assert topo.mode_of("r4") is m.TopologyMode.FOLLOWING
    assert topo.mode_of("r2") is m.TopologyMode.LEAVING
    assert topo.mode_of("ghost") is None


@given(topo=topologies())
def test_predecessor_is_the_nearest_robot_ahead_not_skipped(topo: m.ConvoyTopology) -> None:
    for column in topo.columns:
        for index, robot in enumerate(column.robots):
            ahead = [r for r in column.robots[:index]
                     if topo.modes.get(r) not in m.SKIPPED_MODES]
            assert topo.predecessor_of(robot) == (ahead[-1] if ahead else None)
            if ahead:
                between = column.robots[column.robots.index(ahead[-1]) + 1:index]
                joiners = [r for r in between if topo.modes.get(r) is m.TopologyMode.JOINING]
                assert topo.target_of(robot) == (ahead[-1], len(joiners))
            else:
                assert topo.target_of(robot) == (None, 0)


# ------------------------------------------------------------------------------ grid, misc


def test_grid_cells_must_match_width_times_height() -> None:
    m.OccupancyGrid(resolution_m=0.05, width=3, height=2, cells=bytes(6))
    with pytest.raises(ValidationError, match="expected width"):
        m.OccupancyGrid(resolution_m=0.05, width=3, height=2, cells=bytes(5))
    with pytest.raises(ValidationError):
        m.OccupancyGrid(resolution_m=0.0, width=0, height=0, cells=b"")


def test_operator_command_targets() -> None:
    everyone = m.OperatorCommand(action=m.OperatorAction.ESTOP)
    assert everyone.applies_to("r3")
    some = m.OperatorCommand(action=m.OperatorAction.HOLD, targets=("r1", "r2"))
    assert some.applies_to("r1") and not some.applies_to("r3")


@given(angle=st.floats(min_value=-1e6, max_value=1e6))
def test_wrap_angle_lands_in_the_half_open_interval(angle: float) -> None:
    wrapped = m.wrap_angle(angle)
    assert -math.pi < wrapped <= math.pi
    assert math.isclose(math.cos(wrapped), math.cos(angle), abs_tol=1e-9)
    assert math.isclose(math.sin(wrapped), math.sin(angle), abs_tol=1e-9)
