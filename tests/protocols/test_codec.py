"""The codecs refuse bad bytes with one typed error, and nothing else ever escapes."""

from __future__ import annotations

import json
import struct
import tracemalloc
import zlib

import pytest
from hypothesis import given
from hypothesis import strategies as st

from protocols import codec
from protocols import messages as m
from protocols.codec import decode, encode
from protocols.errors import DecodeError, ProtocolError

pytestmark = pytest.mark.timeout(120)

SCAN = m.LaserScan(
    angle_min_rad=-2.0944, angle_increment_rad=0.00614, seq=12, sender="r0",
    ranges_m=tuple(0.02 + (i % 500) * 0.011 for i in range(682)),
    odom_pose=m.Pose2D(x_m=1.0, y_m=2.0, yaw_rad=0.5),
)
GRID = m.OccupancyGrid(
    resolution_m=0.05, width=24, height=16, origin_x_m=-0.6, origin_y_m=-0.4, sender="mapper",
    cells=bytes((i * 7) % 101 if i % 5 else 0xFF for i in range(24 * 16)),
)
POSE = m.PoseEstimate(pose=m.Pose2D(x_m=1.0, y_m=2.0, yaw_rad=0.1), seq=3, sender="r1")
BINARY_SAMPLES: list[tuple[type[m.Message], m.Message]] = [
    (m.LaserScan, SCAN), (m.OccupancyGrid, GRID)
]


def _reason(data: bytes, msg_type: type[m.Message]) -> str:
    with pytest.raises(DecodeError) as info:
        decode(data, msg_type)
    assert isinstance(info.value, ProtocolError)
    assert str(info.value), "a DecodeError says what is wrong"
    return info.value.reason


# ------------------------------------------------------------------------------ JSON


@pytest.mark.parametrize("data", [
    b"", b"{", b"not json", b"\xff\xfe\x00", b"{'single': 'quotes'}", b'{"pose": }',
    b"null", b"[]", b"42",
])
def test_malformed_json_is_refused(data: bytes) -> None:
    assert _reason(data, m.PoseEstimate) in {"malformed", "invalid"}


def test_invalid_json_values_are_refused_as_invalid() -> None:
    good = json.loads(encode(POSE))
    for change in ({"seq": "three"}, {"pose": {"x_m": "far"}}, {"speed": 1.0},
                   {"frame": "world"}, {"covariance": [0.0] * 8}):
        assert _reason(json.dumps({**good, **change}).encode(), m.PoseEstimate) == "invalid"
    # A number outside its range names the field (protocols.messages, physical ranges).
    assert _reason(json.dumps({**good, "seq": -1}).encode(), m.PoseEstimate) == "range:seq"
    del good["pose"]
    assert _reason(json.dumps(good).encode(), m.PoseEstimate) == "invalid"


def test_non_finite_json_numbers_are_refused() -> None:
    text = encode(m.VelocityCommand(v_mps=0.1, omega_radps=0.0)).decode()
    for bad in ("NaN", "Infinity", "-Infinity", "1e999"):
        data = text.replace('"v_mps":0.1', f'"v_mps":{bad}').encode()
        assert _reason(data, m.VelocityCommand) in {"malformed", "invalid"}


def test_wrong_json_schema_version_is_refused_as_version() -> None:
    doc = json.loads(encode(POSE))
    for version in (0, 2, 99, "1"):
        assert _reason(json.dumps({**doc, "schema_version": version}).encode(),
                       m.PoseEstimate) == "version"


def test_oversized_json_is_refused_before_parsing() -> None:
    padding = " " * (codec.MAX_JSON_BYTES + 1)
    assert _reason(encode(POSE) + padding.encode(), m.PoseEstimate) == "oversized"


def test_deeply_nested_json_is_refused() -> None:
    depth = 100_000
    assert _reason(b"[" * depth + b"]" * depth, m.Path) in {"malformed", "invalid"}


def test_a_payload_of_another_type_is_refused() -> None:
    assert _reason(encode(POSE), m.VelocityCommand) == "invalid"
    assert _reason(encode(SCAN), m.PoseEstimate) in {"malformed", "invalid"}
    assert _reason(encode(POSE), m.LaserScan) == "malformed"  # no "CV" magic


def test_decode_takes_bytearray_and_memoryview() -> None:
    wire = encode(POSE)
    assert decode(bytearray(wire), m.PoseEstimate) == POSE
    assert decode(memoryview(wire), m.PoseEstimate) == POSE
    assert decode(memoryview(encode(SCAN)), m.LaserScan).seq == SCAN.seq


# ------------------------------------------------------------------------------ binary


@pytest.mark.parametrize(("msg_type", "msg"), BINARY_SAMPLES, ids=["scan", "map"])
def test_every_prefix_of_a_binary_payload_is_refused(msg_type: type[m.Message],
                                                     msg: m.Message) -> None:
    wire = encode(msg)
    assert decode(wire, msg_type) is not None
    for cut in range(len(wire)):
        assert _reason(wire[:cut], msg_type) in {"truncated", "malformed"}, f"prefix {cut}"


def test_trailing_bytes_after_a_scan_are_refused() -> None:
    assert _reason(encode(SCAN) + b"\x00\x00", m.LaserScan) == "malformed"


@pytest.mark.parametrize(("msg_type", "msg"), BINARY_SAMPLES, ids=["scan", "map"])
def test_wrong_binary_schema_version_is_refused(msg_type: type[m.Message],
                                                msg: m.Message) -> None:
    wire = bytearray(encode(msg))
    assert wire[3] == m.SCHEMA_VERSION  # offset 3 is the schema version (codec docstring)
    for version in (0, 2, 255):
        wire[3] = version
        assert _reason(bytes(wire), msg_type) == "version"


@pytest.mark.parametrize(("msg_type", "msg"), BINARY_SAMPLES, ids=["scan", "map"])
def test_wrong_magic_or_body_kind_is_refused(msg_type: type[m.Message], msg: m.Message) -> None:
    wire = encode(msg)
    assert _reason(b"XX" + wire[2:], msg_type) == "malformed"
    other = m.OccupancyGrid if msg_type is m.LaserScan else m.LaserScan
    assert _reason(wire, other) == "malformed"


def test_a_scan_claiming_too_many_beams_is_oversized() -> None:
    head = encode(m.LaserScan(angle_min_rad=0.0, angle_increment_rad=0.01, ranges_m=()))
    count_offset = len(head) - 2
    beams = 5000
    wire = head[:count_offset] + struct.pack("<H", beams) + bytes(2 * beams)
    assert _reason(wire, m.LaserScan) == "oversized"


def test_oversized_binary_is_refused_before_parsing() -> None:
    wire = encode(SCAN) + bytes(codec.MAX_BINARY_BYTES)
    assert _reason(wire, m.LaserScan) == "oversized"


def test_a_grid_whose_cells_do_not_match_its_size_is_refused() -> None:
    wire = encode(GRID)
    head_len = len(wire) - len(zlib.compress(GRID.cells, 6))
    short = wire[:head_len] + zlib.compress(GRID.cells[:-1])
    assert _reason(short, m.OccupancyGrid) == "truncated"
    long = wire[:head_len] + zlib.compress(GRID.cells + b"\x00")
    assert _reason(long, m.OccupancyGrid) == "oversized"
    assert _reason(wire[:head_len] + b"not zlib at all", m.OccupancyGrid) == "malformed"


def test_a_zlib_bomb_is_refused_without_inflating_it() -> None:
    # 256 MiB of zeros compress to about 256 kB; the header claims a 100 x 100 grid.
    bomb = zlib.compressobj(9)
    chunk = bytes(1 << 20)
    compressed = b"".join(bomb.compress(chunk) for _ in range(256)) + bomb.flush()
    small = m.OccupancyGrid(resolution_m=0.05, width=100, height=100, cells=bytes(10_000))
    wire = encode(small)
    head_len = len(wire) - len(zlib.compress(small.cells, 6))
    payload = wire[:head_len] + compressed
    tracemalloc.start()
    try:
        reason = _reason(payload, m.OccupancyGrid)
        _, peak_bytes = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert reason == "oversized"
    # The payload itself is copied once (bytes(data)); inflating would need 256 MiB.
    assert peak_bytes < 4 * len(payload) + (8 << 20), f"peak {peak_bytes} bytes"


def test_scan_wire_size_for_682_beams() -> None:
    wire = encode(SCAN)
    assert len(wire) <= 1600
    # With the longest ASCII sender id a NodeId allows, still within the budget.
    longest = SCAN.model_copy(update={"sender": "x" * 64})
    assert len(encode(longest)) <= 1600
    assert len(encode(longest)) == len(wire) + 62


# ------------------------------------------------------------------------------ fuzzing


@pytest.mark.parametrize("msg_type", m.MESSAGE_TYPES, ids=lambda t: t.KIND)
@given(data=st.binary(max_size=512))
def test_random_bytes_raise_only_decode_error(msg_type: type[m.Message], data: bytes) -> None:
    try:
        decode(data, msg_type)
    except DecodeError as exc:
        assert exc.reason in {"malformed", "invalid", "truncated", "oversized", "version"}


@pytest.mark.parametrize(("msg_type", "msg"), BINARY_SAMPLES, ids=["scan", "map"])
@given(data=st.data())
def test_corrupted_binary_raises_only_decode_error(msg_type: type[m.Message], msg: m.Message,
                                                   data: st.DataObject) -> None:
    wire = bytearray(encode(msg))
    for _ in range(data.draw(st.integers(1, 8))):
        index = data.draw(st.integers(0, len(wire) - 1))
        wire[index] = data.draw(st.integers(0, 255))
    try:
        decoded = decode(bytes(wire), msg_type)
    except DecodeError as exc:
        assert exc.reason
        return
    # Accepted: a valid message of that type, which the wire carries unchanged.
    assert isinstance(decoded, msg_type)
    assert decode(encode(decoded), msg_type) == decoded


@given(data=st.data())
def test_corrupted_json_raises_only_decode_error(data: st.DataObject) -> None:
    wire = bytearray(encode(POSE))
    for _ in range(data.draw(st.integers(1, 4))):
        index = data.draw(st.integers(0, len(wire) - 1))
        wire[index] = data.draw(st.integers(0, 255))
    try:
        decoded = decode(bytes(wire), m.PoseEstimate)
    except DecodeError as exc:
        assert exc.reason
        return
    # Accepted: a valid pose with the original's fields, which the wire carries unchanged.
    assert isinstance(decoded, m.PoseEstimate)
    assert decode(encode(decoded), m.PoseEstimate) == decoded
    assert decoded.model_dump().keys() == POSE.model_dump().keys()


@pytest.mark.parametrize("msg_type", m.MESSAGE_TYPES, ids=lambda t: t.KIND)
@given(raw=st.binary(max_size=300))
def test_decoder_for_agrees_with_decode(msg_type: type[m.Message], raw: bytes) -> None:
    """The subscriber's specialised decoder accepts and refuses exactly what decode does."""
    fast = codec.decoder_for(msg_type)
    candidates = [raw, bytearray(raw), memoryview(raw)]
    for data in candidates:
        try:
            expected = codec.decode(data, msg_type)
        except codec.DecodeError as exc:
            with pytest.raises(codec.DecodeError) as got:
                fast(data)
            assert got.value.reason == exc.reason
        else:
            assert fast(data) == expected


def test_decoder_for_decodes_valid_payloads() -> None:
    pose = m.PoseEstimate(pose=m.Pose2D(x_m=1.5, y_m=-2.0, yaw_rad=0.5), seq=7, sender="r1")
    assert codec.decoder_for(m.PoseEstimate)(codec.encode(pose)) == pose
    scan = m.LaserScan(angle_min_rad=-2.0, angle_increment_rad=0.01, ranges_m=(1.0, 0.0, 2.5),
                       sender="r0")
    assert codec.decoder_for(m.LaserScan)(codec.encode(scan)) == codec.decode(
        codec.encode(scan), m.LaserScan)
    with pytest.raises(codec.DecodeError) as exc:
        codec.decoder_for(m.PoseEstimate)(b'{"schema_version": 2}')
    assert exc.value.reason == "version"
