"""Tests of the Arduino link frames: golden vectors, round trips, decoder resynchronisation."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocols.arduino_link import (
    MAX_ENCODED_FRAME_BYTES,
    Ack,
    Arm,
    Estop,
    Frame,
    FrameDecoder,
    FrameValueError,
    Hello,
    Nack,
    Ping,
    SetParams,
    SetWheels,
    Telemetry,
    cobs_decode,
    cobs_encode,
    crc16_ccitt_false,
    decode_frame,
    encode_frame,
    encode_set_wheels,
    frame_from_fields,
    frame_to_fields,
)
from protocols.errors import DecodeError

GOLDEN_PATH = Path(__file__).resolve().parents[2] / "protocols" / "golden" / "arduino_frames.json"
GOLDEN: dict[str, Any] = json.loads(GOLDEN_PATH.read_text())

u8 = st.integers(0, 0xFF)
u16 = st.integers(0, 0xFFFF)
i16 = st.integers(-0x8000, 0x7FFF)
u32 = st.integers(0, 0xFFFFFFFF)
i32 = st.integers(-0x80000000, 0x7FFFFFFF)

FRAMES: st.SearchStrategy[Frame] = st.one_of(
    st.builds(SetWheels, i16, i16, u16),
    st.builds(SetParams, u16, u16, u16, u16, u16, u16),
    st.just(Arm()),
    st.just(Estop()),
    st.just(Ping()),
    st.builds(Hello, u8, u8, u8, u8, u8),
    st.builds(Telemetry, u32, i32, i32, i16, i16, u8),
    st.builds(Ack, u8, u8),
    st.builds(Nack, u8, u8),
)


def test_crc_check_value_matches_golden_file() -> None:
    check = GOLDEN["crc16"]
    assert crc16_ccitt_false(check["check_ascii"].encode()) == int(check["check"], 16) == 0x29B1


def test_cobs_known_examples() -> None:
    assert cobs_encode(b"\x00") == b"\x01\x01"
    assert cobs_encode(b"\x11\x22\x00\x33") == b"\x03\x11\x22\x02\x33"
    assert cobs_decode(b"\x03\x11\x22\x02\x33") == b"\x11\x22\x00\x33"


def test_golden_file_covers_every_frame_type() -> None:
    types = {vector["type"] for vector in GOLDEN["frames"]}
    expected = {"SET_WHEELS", "SET_PARAMS", "ARM", "ESTOP", "PING", "HELLO", "TELEMETRY"}
    assert types >= expected | {"ACK", "NACK"}


@pytest.mark.parametrize("vector", GOLDEN["frames"], ids=lambda v: v["name"])
def test_golden_encode_and_decode(vector: dict[str, Any]) -> None:
    frame = frame_from_fields(vector["type"], vector["fields"])
    assert encode_frame(frame, vector["seq"]).hex() == vector["hex"]
    received = decode_frame(bytes.fromhex(vector["hex"]))
    assert received.seq == vector["seq"]
    assert received.frame.TYPE.name == vector["type"]
    assert frame_to_fields(received.frame) == vector["fields"]


@pytest.mark.parametrize("vector", GOLDEN["invalid"], ids=lambda v: v["name"])
def test_golden_invalid_frames_rejected_with_reason(vector: dict[str, Any]) -> None:
    with pytest.raises(DecodeError) as info:
        decode_frame(bytes.fromhex(vector["hex"]))
    assert info.value.reason == vector["reason"]
    decoder = FrameDecoder()
    assert decoder.feed(bytes.fromhex(vector["hex"])) == []
    assert decoder.rejected == {vector["reason"]: 1}


def test_out_of_range_fields_refused() -> None:
    with pytest.raises(FrameValueError):
        SetWheels(40000, 0, 100)
    with pytest.raises(FrameValueError):
        Telemetry(-1, 0, 0, 0, 0, 0)
    with pytest.raises(FrameValueError):
        encode_frame(Arm(), 256)
    with pytest.raises(FrameValueError):
        frame_from_fields("ARM", {"extra": 1})


@settings(max_examples=300, deadline=None)
@given(frame=FRAMES, seq=u8)
def test_round_trip_every_frame_type(frame: Frame, seq: int) -> None:
    wire = encode_frame(frame, seq)
    assert wire.endswith(b"\x00") and b"\x00" not in wire[:-1]
    assert len(wire) - 1 <= MAX_ENCODED_FRAME_BYTES
    received = decode_frame(wire)
    assert received.seq == seq and received.frame == frame
    assert FrameDecoder().feed(wire) == [received]


def _cobs_decode_reference(data: bytes) -> bytes:
    """COBS decoded block by block, straight from the definition."""
    out = bytearray()
    i = 0
    while i < len(data):
        code = data[i]
        if code == 0 or i + code > len(data) or 0 in data[i + 1:i + code]:
            raise DecodeError("bad COBS", reason="cobs")
        out += data[i + 1:i + code]
        i += code
        if code != 255 and i < len(data):
            out.append(0)
    return bytes(out)


@settings(max_examples=400, deadline=None)
@given(data=st.one_of(st.binary(max_size=40),
                      st.lists(st.sampled_from([b"\x00", b"\x01", b"\xff", bytes(range(1, 255))]),
                               max_size=6).map(b"".join)))
def test_cobs_agrees_with_its_definition(data: bytes) -> None:
    encoded = cobs_encode(data)
    assert b"\x00" not in encoded
    assert cobs_decode(encoded) == _cobs_decode_reference(encoded) == data


@settings(max_examples=400, deadline=None)
@given(data=st.binary(max_size=60))
def test_cobs_decode_refuses_what_the_definition_refuses(data: bytes) -> None:
    try:
        expected: bytes | None = _cobs_decode_reference(data)
    except DecodeError:
        expected = None
    if expected is None:
        with pytest.raises(DecodeError) as info:
            cobs_decode(data)
        assert info.value.reason == "cobs"
    else:
        assert cobs_decode(data) == expected


@settings(max_examples=300, deadline=None)
@given(left=i16, right=i16, ttl=u16, seq=u8)
def test_encode_set_wheels_is_the_frames_encoding(left: int, right: int, ttl: int,
                                                  seq: int) -> None:
    assert encode_set_wheels(left, right, ttl, seq) == encode_frame(SetWheels(left, right, ttl),
                                                                    seq)


@pytest.mark.parametrize(("left", "right", "ttl", "seq", "named"), [
    (40000, 0, 100, 0, "left_mradps"), (0, -40000, 100, 0, "right_mradps"),
    (0, 0, -1, 0, "ttl_ms"), (0, 0, 100, 256, "seq"), (0.5, 0, 100, 0, "left_mradps"),
])
def test_encode_set_wheels_names_a_value_out_of_range(left: Any, right: int, ttl: int, seq: int,
                                                      named: str) -> None:
    with pytest.raises(FrameValueError, match=named):
        encode_set_wheels(left, right, ttl, seq)


@settings(max_examples=200, deadline=None)
@given(frame=FRAMES, seq=u8)
def test_a_decoded_frame_is_the_frame_that_was_sent(frame: Frame, seq: int) -> None:
    # Decoded frames are filled in without their constructor: they must still be equal,
    # hash alike, print alike and stay frozen.
    received = decode_frame(encode_frame(frame, seq))
    assert type(received.frame) is type(frame)
    assert received.frame == frame and hash(received.frame) == hash(frame)
    assert repr(received.frame) == repr(frame)
    assert frame_to_fields(received.frame) == frame_to_fields(frame)
    with pytest.raises(AttributeError):
        received.frame.TYPE_ = 1  # type: ignore[attr-defined]


@settings(max_examples=300, deadline=None)
@given(garbage=st.binary(max_size=200), frame=FRAMES, seq=u8)
def test_decoder_survives_garbage_then_recovers(garbage: bytes, frame: Frame, seq: int) -> None:
    decoder = FrameDecoder()
    decoder.feed(garbage)
    # The frame's own leading delimiter terminates whatever partial garbage is buffered.
    frames = decoder.feed(b"\x00" + encode_frame(frame, seq))
    assert frames[-1].frame == frame and frames[-1].seq == seq


@settings(max_examples=200, deadline=None)
@given(
    frames=st.lists(st.tuples(FRAMES, u8), min_size=2, max_size=8),
    data=st.data(),
)
def test_decoder_dropped_byte_loses_only_that_frame(
    frames: list[tuple[Frame, int]], data: st.DataObject
) -> None:
    wires = [encode_frame(frame, seq) for frame, seq in frames]
    victim = data.draw(st.integers(0, len(wires) - 1))
    drop_at = data.draw(st.integers(0, len(wires[victim]) - 2))
    damaged = wires[victim][:drop_at] + wires[victim][drop_at + 1 :]
    stream = b"".join(wires[:victim]) + damaged + b"".join(wires[victim + 1 :])
    decoder = FrameDecoder()
    received: list[Any] = []
    # Feed in random chunk sizes: the decoder must not depend on read boundaries.
    position = 0
    while position < len(stream):
        size = data.draw(st.integers(1, 16))
        received += decoder.feed(stream[position : position + size])
        position += size
    expected = [(f, s) for i, (f, s) in enumerate(frames) if i != victim]
    assert [(r.frame, r.seq) for r in received] == expected
    assert decoder.resyncs == 1
    assert decoder.frames_ok == len(expected)


@settings(max_examples=300, deadline=None)
@given(stream=st.binary(max_size=400))
def test_decoder_never_raises_on_random_bytes(stream: bytes) -> None:
    decoder = FrameDecoder()
    for received in decoder.feed(stream):
        assert isinstance(received.frame, Frame)


def test_oversized_frame_discarded_up_to_next_delimiter() -> None:
    decoder = FrameDecoder()
    good = encode_frame(Ping(), 1)
    frames = decoder.feed(b"\x05" * 500 + b"\x00" + good)
    assert [r.frame for r in frames] == [Ping()]
    assert decoder.rejected == {"oversized": 1}


def test_concatenated_frames_and_empty_delimiters() -> None:
    wires = b"\x00\x00" + encode_frame(Arm(), 1) + b"\x00" + encode_frame(SetWheels(1, -1, 5), 2)
    frames = FrameDecoder().feed(wires)
    assert [(r.seq, r.frame) for r in frames] == [(1, Arm()), (2, SetWheels(1, -1, 5))]


def test_hello_reset_causes_named() -> None:
    assert Hello(1, 0, 1, 0, 0x0A).reset_causes == ("external", "watchdog")
    assert Hello(1, 0, 1, 0, 0).reset_causes == ()
