"""SCIP 2.0 encode/decode: round trips, line straddling, checksums, truncation, garbage."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocols import scip
from protocols.errors import DecodeError

pytestmark = pytest.mark.timeout(60)

MD_ECHO = b"MD0044072501000"


def _full_scan(ranges_mm: list[int], *, timestamp_ms: int = 1234) -> bytes:
    return scip.encode_scan_reply(MD_ECHO, "99", timestamp_ms, ranges_mm)


# ------------------------------------------------------------------------- known bytes


def test_status_checksums_match_the_sensor() -> None:
    assert scip.encode_reply(b"QT", "00") == b"QT\n00P\n\n"
    assert scip.encode_reply(b"MD0044072501000", "99").split(b"\n")[1] == b"99b"


def test_pp_reply_checksums_match_the_manual_example() -> None:
    raw = scip.encode_info_reply(b"PP", "00", scip.encode_parameters(scip.DEFAULT_PARAMETERS))
    lines = raw.split(b"\n")
    assert b"DMIN:20;4" in lines
    assert b"DMAX:5600;_" in lines
    assert b"AMIN:44;7" in lines
    assert b"AMAX:725;o" in lines
    assert b"AFRT:384;6" in lines
    assert b"SCAN:600;e" in lines


def test_decode_parameters_and_geometry() -> None:
    raw = b"PP\n00P\nDMIN:20;4\nDMAX:5600;_\nARES:1024;\\\nAMIN:44;7\nAMAX:725;o\nAFRT:384;6\nSCAN:600;e\n\n"
    params = scip.decode_parameters(scip.decode_info(scip.parse_reply(raw)))
    assert (params.min_range_mm, params.max_range_mm) == (20, 5600)
    assert (params.first_step, params.last_step, params.front_step) == (44, 725, 384)
    assert params.scan_period_s == pytest.approx(0.1)
    assert params.step_angle_rad(384) == 0.0
    assert params.step_angle_rad(44) == pytest.approx(-340 * 2 * 3.141592653589793 / 1024)
    assert params.step_angle_rad(725) == pytest.approx(
        -params.step_angle_rad(44) + params.angle_increment_rad
    )


def test_three_char_value_from_the_manual() -> None:
    # "1Dh" is the manual's worked example: 0x01 << 12 | 0x14 << 6 | 0x38 = 5432.
    assert scip.decode_value(b"1Dh") == 5432
    assert scip.encode_value(5432, 3) == b"1Dh"


def test_command_builders() -> None:
    assert scip.build_vv() == b"VV\n"
    assert scip.build_pp() == b"PP\n"
    assert scip.build_qt(tag="stop") == b"QTstop\n"
    md = scip.build_md(start_step=44, end_step=725, cluster_count=1, scan_interval=0, num_scans=0)
    assert md == b"MD0044072501000\n"
    assert (
        scip.build_md(
            start_step=0, end_step=768, cluster_count=3, num_scans=5, encoding_chars=2, tag="t1"
        )
        == b"MS0000076803005t1\n"
    )
    assert scip.build_gd(start_step=44, end_step=725) == b"GD0044072501\n"
    with pytest.raises(ValueError):
        scip.build_md(start_step=700, end_step=44)
    with pytest.raises(ValueError):
        scip.build_vv(tag="x" * 17)
    with pytest.raises(ValueError):
        scip.build_vv(tag="a b")


def test_full_scan_of_682_steps_decodes() -> None:
    ranges = [20 + (i * 37) % 5580 for i in range(682)]
    raw = _full_scan(ranges, timestamp_ms=(1 << 24) + 17)
    # 682 * 3 = 2046 chars: 31 full lines of 64 + one of 62; a value straddles line ends.
    scan = scip.decode_scan(scip.parse_reply(raw))
    assert scan.ranges_mm == tuple(ranges)
    assert scan.timestamp_ms == 17  # the 24-bit timer wraps
    assert (scan.start_step, scan.end_step, scan.cluster_count) == (44, 725, 1)
    assert scan.remaining_scans == 0
    assert scan.scan_interval == 0


def test_value_straddling_two_lines() -> None:
    # 22 values = 66 chars: the 22nd value spans the first line's last char and the next line.
    ranges = list(range(1000, 1022))
    raw = scip.encode_scan_reply(b"GD0000002101", "00", 5, ranges)
    lines = raw.split(b"\n")
    assert len(lines[3]) == 65 and len(lines[4]) == 3
    assert scip.decode_scan(scip.parse_reply(raw)).ranges_mm == tuple(ranges)


def test_tag_is_echoed() -> None:
    raw = scip.encode_scan_reply(b"MD0044004401007abc", "99", 0, [500])
    scan = scip.decode_scan(scip.parse_reply(raw))
    assert scan.tag == "abc"
    assert scan.remaining_scans == 7


def test_md_ack_is_not_a_scan() -> None:
    reply = scip.parse_reply(b"MD0044072501000\n00P\n\n")
    assert reply.status == "00"
    with pytest.raises(DecodeError) as info:
        scip.decode_scan(reply)
    assert info.value.reason == "status"


def test_error_status_decodes_to_a_meaning() -> None:
    reply = scip.parse_reply(scip.encode_reply(b"MD0044999901000", "04"))
    assert scip.status_meaning(reply.command, reply.status) == "end step is out of range"
    assert not scip.status_is_ok(reply.command, reply.status)
    assert scip.status_is_ok("BM", "02")
    assert scip.status_is_ok("MD", "99")
    assert not scip.status_is_ok("GD", "99")
    assert scip.status_meaning("XX", "0E") == "undefined command (2)"
    assert "hardware" in scip.status_meaning("MD", "55")


def test_error_readings() -> None:
    assert scip.is_error_reading(0)
    assert scip.is_error_reading(19)
    assert not scip.is_error_reading(20)
    assert scip.error_code_meaning(19) == "non-measurable step"
    assert scip.error_code_meaning(12) == "other error"


def test_find_reply_end_frames_a_stream() -> None:
    stream = b"QT\n00P\n\n" + _full_scan([100, 200])
    first = scip.find_reply_end(stream)
    assert stream[:first] == b"QT\n00P\n\n"
    second = scip.find_reply_end(stream, first)
    assert second == len(stream)
    assert scip.find_reply_end(stream, second) == -1


# ------------------------------------------------------------------------- failures


def _reason(raw: bytes) -> str:
    with pytest.raises(DecodeError) as info:
        scip.decode_scan(scip.parse_reply(raw))
    return info.value.reason


def test_data_checksum_failure() -> None:
    raw = bytearray(_full_scan([1000] * 682))
    raw[40] = raw[40] + 1 if raw[40] < 0x6F else raw[40] - 1
    assert _reason(bytes(raw)) == "checksum"


def test_status_checksum_failure() -> None:
    assert _reason(b"MD0044072501000\n99c\n\n") == "checksum"


def test_truncated_replies() -> None:
    raw = _full_scan([1000] * 682)
    assert _reason(raw[:-1]) == "truncated"
    # Drop a whole data line: checksums still fine, count no longer matches the echo.
    lines = raw.split(b"\n")
    assert _reason(b"\n".join(lines[:-4] + lines[-3:])) in ("truncated", "malformed")
    assert _reason(b"MD0044072501000\n99b\n\n") == "truncated"
    assert _reason(b"MD004407\n99b\n\n") == "truncated"


def test_info_line_without_separator_is_rejected() -> None:
    with pytest.raises(DecodeError):
        scip.parse_reply(b"VV\n00P\nPROT:SCIP 2.0X\n\n")


def test_pp_missing_key_is_rejected() -> None:
    with pytest.raises(DecodeError) as info:
        scip.decode_parameters({"DMIN": "20"})
    assert info.value.reason == "truncated"
    with pytest.raises(DecodeError):
        scip.decode_parameters(
            {
                "DMIN": "20",
                "DMAX": "x",
                "ARES": "1024",
                "AMIN": "44",
                "AMAX": "725",
                "AFRT": "384",
                "SCAN": "600",
            }
        )


# ------------------------------------------------------------------------- properties


@given(
    st.lists(st.integers(min_value=0, max_value=(1 << 18) - 1), max_size=800),
    st.integers(min_value=0, max_value=(1 << 24) - 1),
)
@settings(max_examples=150, deadline=None)
def test_md_scan_round_trip(ranges: list[int], timestamp_ms: int) -> None:
    if not ranges:
        ranges = [0]
    echo = f"MD0000{len(ranges) - 1:04d}01000".encode()
    scan = scip.decode_scan(
        scip.parse_reply(scip.encode_scan_reply(echo, "99", timestamp_ms, ranges))
    )
    assert scan.ranges_mm == tuple(ranges)
    assert scan.timestamp_ms == timestamp_ms


@given(
    st.lists(st.integers(min_value=0, max_value=4095), min_size=1, max_size=300),
    st.integers(min_value=1, max_value=99),
)
@settings(max_examples=100, deadline=None)
def test_gs_scan_round_trip_with_clusters(values: list[int], cluster: int) -> None:
    # With clustering the sensor sends ceil(steps / cluster) readings.
    steps = len(values) * cluster
    echo = f"GS0000{steps - 1:04d}{cluster:02d}".encode()
    raw = scip.encode_scan_reply(echo, "00", 0, values, encoding_chars=2)
    assert scip.decode_scan(scip.parse_reply(raw)).ranges_mm == tuple(values)


@given(
    st.integers(min_value=1, max_value=4).flatmap(
        lambda w: st.tuples(st.just(w), st.integers(min_value=0, max_value=(1 << (6 * w)) - 1))
    )
)
def test_value_round_trip(width_value: tuple[int, int]) -> None:
    width, value = width_value
    assert scip.decode_value(scip.encode_value(value, width)) == value


@given(
    st.lists(
        st.tuples(
            st.from_regex(r"[A-Z]{4}", fullmatch=True),
            st.text(st.characters(min_codepoint=0x20, max_codepoint=0x7E), max_size=40),
        ),
        max_size=8,
    )
)
def test_info_round_trip(items: list[tuple[str, str]]) -> None:
    decoded = scip.decode_info(scip.parse_reply(scip.encode_info_reply(b"VV", "00", items)))
    assert decoded == dict(items)


@given(st.binary(max_size=400))
@settings(max_examples=400)
def test_garbage_raises_only_decode_error(raw: bytes) -> None:
    for candidate in (
        raw,
        raw + b"\n\n",
        b"MD0044072501000\n99b\n" + raw + b"\n\n",
        b"PP\n00P\n" + raw + b"\n\n",
    ):
        try:
            reply = scip.parse_reply(candidate)
            if reply.command in scip.INFO_COMMANDS:
                scip.decode_parameters(scip.decode_info(reply))
            else:
                scip.decode_scan(reply)
        except DecodeError:
            pass


@given(st.lists(st.integers(min_value=0, max_value=5600), min_size=1, max_size=700), st.data())
@settings(max_examples=200, deadline=None)
def test_any_single_byte_corruption_is_detected_or_harmless(
    ranges: list[int], data: st.DataObject
) -> None:
    echo = f"MD0000{len(ranges) - 1:04d}01000".encode()
    raw = bytearray(scip.encode_scan_reply(echo, "99", 0, ranges))
    index = data.draw(st.integers(min_value=0, max_value=len(raw) - 1))
    raw[index] = data.draw(
        st.integers(min_value=0, max_value=255).filter(lambda b: b != raw[index])
    )
    try:
        scan = scip.decode_scan(scip.parse_reply(bytes(raw)))
    except DecodeError:
        return
    # Every check passed: the change hit an echo field that does not shape the readings
    # (scan interval, remaining scans), so the readings must be intact.
    assert scan.ranges_mm == tuple(ranges)
