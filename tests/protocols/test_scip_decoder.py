"""The scan decoder against the definition it replaced: one Python step per value.

``decode_values`` packs a block's values with integer masks instead of reading them character
by character; these tests hold it to the per-character definition of the encoding (each
character − 0x30, most significant first) on the virtual URG-04LX's scans, on every edge of
the encoding, and on the errors it must still raise.
"""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from convoy_runtime.tools.sim.virtual_urg import VirtualUrg
from protocols import scip
from protocols.errors import DecodeError

pytestmark = pytest.mark.timeout(60)

MD_ALL = b"MD0044072501000\n"


def _reference(data: bytes, width: int) -> list[int]:
    """The encoding's definition, one value at a time (the decoder before it was packed)."""
    values = []
    for i in range(0, len(data), width):
        value = 0
        for char in data[i : i + width]:
            value = (value << 6) | (char - 0x30)
        values.append(value)
    return values


def _reason(data: bytes, width: int) -> tuple[str, str]:
    with pytest.raises(DecodeError) as info:
        scip.decode_values(data, width)
    return info.value.reason, str(info.value)


def _virtual_scans(count: int, *, dropout: float) -> list[bytes]:
    """Raw MD replies of the virtual URG-04LX, 682 readings with noise and error codes."""
    urg = VirtualUrg(noise_sigma_m=0.01, seed=7, dropout_probability=dropout, now_s=0.0)
    ack = scip.parse_reply(urg.receive(MD_ALL, 0.0))
    assert ack.status == "00"
    replies: list[bytes] = []
    now_s = 0.0
    while len(replies) < count:
        now_s += urg.scan_period_s
        raw = urg.poll(now_s)
        while (end := scip.find_reply_end(raw)) >= 0:
            replies.append(raw[:end])
            raw = raw[end:]
    return replies[:count]


@pytest.mark.parametrize("dropout", [0.0, 0.2])
def test_virtual_urg_scans_decode_as_the_definition_says(dropout: float) -> None:
    for raw in _virtual_scans(5, dropout=dropout):
        reply = scip.parse_reply(raw)
        block = b"".join(reply.lines[1:])
        expected = _reference(block, 3)
        assert len(expected) == 682
        assert scip.decode_values(block, 3) == expected
        scan = scip.decode_scan(reply)
        assert scan.ranges_mm == tuple(expected)
        assert type(scan.ranges_mm) is tuple
        if dropout:
            assert any(r < scip.MIN_VALID_RANGE_MM for r in scan.ranges_mm)


@pytest.mark.parametrize("width", [2, 3])
def test_edges_of_the_encoding(width: int) -> None:
    top = (1 << (6 * width)) - 1
    cases = [
        b"",
        b"0" * width,  # 0: error code 0 (possibly an object at 22 m)
        b"o" * width,  # 0x6F in every character: the largest value
        b"o" * (width * 682),
        b"0" * (width * 682),
        bytes(range(0x30, 0x70)) * width,  # every character in every position
        scip.encode_values(list(range(20)), width),  # the sensor's error codes
        scip.encode_values([min(5600, top), 4095, 20, 19, top, 1], width),  # about the limits
    ]
    for data in cases:
        assert scip.decode_values(data, width) == _reference(data, width), data[:12]
    assert scip.decode_values(b"o" * width, width) == [top]


@given(st.integers(min_value=2, max_value=3).flatmap(
    lambda w: st.tuples(st.just(w), st.binary(max_size=900).map(
        lambda b: bytes(0x30 + (c & 0x3F) for c in b[: len(b) - len(b) % w])))))
@settings(max_examples=300, deadline=None)
def test_any_block_decodes_as_the_definition_says(width_block: tuple[int, bytes]) -> None:
    width, block = width_block
    assert scip.decode_values(block, width) == _reference(block, width)


@pytest.mark.parametrize("width", [2, 3])
def test_bad_blocks_are_refused_with_the_same_errors(width: int) -> None:
    assert _reason(b"0" * (width * 10 + 1), width) == (
        "truncated", f"scan data of {width * 10 + 1} characters is not a multiple of {width}")
    for bad in (0x2F, 0x70, 0x0A, 0xFF):
        block = bytearray(b"1" * (width * 682))
        block[1000] = bad
        assert _reason(bytes(block), width) == (
            "malformed", "SCIP data has a character outside 0x30..0x6F")
    assert _reason(b"000000", 4) == ("malformed", "scan data width 4 is not 2 or 3")


def test_a_checksum_error_in_a_real_scan_is_still_refused() -> None:
    raw = bytearray(_virtual_scans(1, dropout=0.1)[0])
    lines = raw.split(b"\n")
    offset = len(lines[0]) + len(lines[1]) + len(lines[2]) + 3 + 10  # inside the 1st data line
    raw[offset] = raw[offset] + 1 if raw[offset] < 0x6F else raw[offset] - 1
    with pytest.raises(DecodeError) as info:
        scip.decode_scan(scip.parse_reply(bytes(raw)))
    assert info.value.reason == "checksum"
