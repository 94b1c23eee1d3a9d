"""Bad input refused: every decoder fuzzed, and a running convoy sprayed with garbage.

Each decoder may only return a valid value or raise its documented error (``DecodeError`` for
wire data, ``ConfigError`` for config files); the live test checks that the robots count what
they reject in their status and keep tracking.
"""

from __future__ import annotations

import json
import math
import random
import time
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from convoy_runtime.engine.config import AgentSettings, load_settings
from convoy_runtime.engine.errors import ConfigError
from convoy_runtime.tools.bench.bus import sample_messages
from protocols import scip
from protocols.arduino_link import FrameDecoder, Telemetry, encode_frame
from protocols.codec import decode, encode
from protocols.errors import DecodeError
from protocols.messages import MESSAGE_TYPES, Message

FUZZ = settings(max_examples=60, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
SAMPLES = sample_messages()

# Finite extremes too: a float64's largest, the square that overflows, subnormals, ints past 2^63.
extremes = st.sampled_from([1.7976931348623157e308, -1e308, 1e155, -1e155, 5e-324, 1e4 + 1e-9,
                            2**63, -(2**63), 2**64 + 1])
json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats() | extremes
    | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=12), inner,
                                                                max_size=6),
    max_leaves=20,
)


def _decode_or_refuse(payload: bytes, msg_type: type[Message]) -> None:
    try:
        msg = decode(payload, msg_type)
    except DecodeError as exc:
        assert exc.reason
        return
    assert isinstance(msg, msg_type)
    # Whatever was accepted is a valid message again on the wire.
    assert decode(encode(msg), msg_type) == msg


def _mutate(data: bytes, rnd: random.Random) -> bytes:
    out = bytearray(data)
    for _ in range(rnd.randint(1, 8)):
        op = rnd.randrange(4)
        if op == 0 and out:
            out[rnd.randrange(len(out))] = rnd.randrange(256)
        elif op == 1 and out:
            del out[rnd.randrange(len(out)):]
        elif op == 2:
            out.insert(rnd.randrange(len(out) + 1), rnd.randrange(256))
        elif out:
            i = rnd.randrange(len(out))
            del out[i:i + rnd.randint(1, 16)]
    return bytes(out)


# -- Zenoh payloads --------------------------------------------------------------------------


@pytest.mark.parametrize("msg_type", MESSAGE_TYPES, ids=lambda t: t.KIND)
@FUZZ
@given(payload=st.binary(max_size=512))
def test_every_message_type_refuses_random_bytes(msg_type: type[Message],
                                                 payload: bytes) -> None:
    _decode_or_refuse(payload, msg_type)


@pytest.mark.parametrize("msg_type", MESSAGE_TYPES, ids=lambda t: t.KIND)
@FUZZ
@given(obj=st.dictionaries(st.sampled_from(["schema_version", "stamp_ns", "seq", "sender",
                                            "pose", "twist", "action", "robot_id", "state",
                                            "columns", "version", "v_mps", "ttl_ms",
                                            "ranges_m", "cells", "targets"]) | st.text(max_size=8),
                           json_values, max_size=8))
def test_every_message_type_refuses_random_json(msg_type: type[Message],
                                                obj: dict[str, Any]) -> None:
    _decode_or_refuse(json.dumps(obj, allow_nan=True).encode(), msg_type)


@pytest.mark.parametrize("msg_type", MESSAGE_TYPES, ids=lambda t: t.KIND)
@FUZZ
@given(seed=st.integers(0, 2**32 - 1))
def test_every_message_type_refuses_mutated_payloads(msg_type: type[Message], seed: int) -> None:
    valid = encode(SAMPLES[msg_type.KIND])
    _decode_or_refuse(_mutate(valid, random.Random(seed)), msg_type)


# -- Arduino frames --------------------------------------------------------------------------


@FUZZ
@given(noise=st.lists(st.binary(max_size=64), max_size=8), seed=st.integers(0, 2**16))
def test_frame_decoder_resyncs_after_garbage(noise: list[bytes], seed: int) -> None:
    decoder = FrameDecoder()
    rnd = random.Random(seed)
    frames = [Telemetry(1000 + i, i, -i, 10, -10, 0) for i in range(len(noise) + 1)]
    stream = bytearray()
    for i, frame in enumerate(frames):
        stream += encode_frame(frame, i)
        if i < len(noise):
            # Garbage between frames, ended by a delimiter (else it merges into the next frame).
            stream += noise[i] + b"\x00"
    got = []
    pos = 0
    while pos < len(stream):  # any chunking
        step = rnd.randint(1, 40)
        got.extend(decoder.feed(bytes(stream[pos:pos + step])))
        pos += step
    telemetry = [r.frame for r in got if isinstance(r.frame, Telemetry)]
    # The first and the last frame are never damaged by noise after/before them.
    assert frames[-1] in telemetry
    assert all(isinstance(r.frame, Telemetry) or r.frame is not None for r in got)
    assert decoder.frames_ok == len(got)


@FUZZ
@given(data=st.binary(max_size=1024))
def test_frame_decoder_never_raises(data: bytes) -> None:
    decoder = FrameDecoder()
    frames = decoder.feed(data) + decoder.feed(b"\x00")
    assert decoder.frames_ok == len(frames)
    assert all(count > 0 for count in decoder.rejected.values())


# -- SCIP replies ----------------------------------------------------------------------------


def _scip_decode(raw: bytes) -> None:
    """Refused with a reason, or accepted as what the bytes say: a scan whose readings are
    as many as its echo announces, each a 24-bit value, and which encodes back to a reply
    that decodes to the same scan."""
    try:
        reply = scip.parse_reply(raw)
    except DecodeError as exc:
        assert exc.reason
        return
    assert raw.startswith(reply.echo + b"\n") and len(reply.status) == 2
    try:
        scan = scip.decode_scan(reply)
    except DecodeError as exc:
        assert exc.reason
        return
    steps = scan.end_step - scan.start_step + 1
    assert len(scan.ranges_mm) == -(-steps // max(1, scan.cluster_count)), scan
    assert all(0 <= r < 1 << 24 for r in scan.ranges_mm)
    chars = 2 if reply.command in ("MS", "GS") else 3
    again = scip.encode_scan_reply(reply.echo, reply.status, scan.timestamp_ms, scan.ranges_mm,
                                   encoding_chars=chars)
    assert scip.decode_scan(scip.parse_reply(again)) == scan


@FUZZ
@given(raw=st.binary(max_size=400))
def test_scip_refuses_random_bytes(raw: bytes) -> None:
    _scip_decode(raw)
    _scip_decode(raw + b"\n\n")


@FUZZ
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 200))
def test_scip_refuses_mutated_scans(seed: int, n: int) -> None:
    rnd = random.Random(seed)
    # The echo announces exactly the n readings that follow (steps 44 .. 44 + n - 1).
    echo = f"GD0044{44 + n - 1:04d}00".encode()
    valid = scip.encode_scan_reply(echo, "00", rnd.randrange(1 << 24),
                                   [rnd.randrange(4096) for _ in range(n)])
    scip.decode_scan(scip.parse_reply(valid))  # the unmutated reply decodes
    mutated = _mutate(valid, rnd)
    _scip_decode(mutated)
    _scip_decode(mutated.rstrip(b"\n") + b"\n\n")


# -- config files ----------------------------------------------------------------------------


def _load(tmp_path: Path, text: str) -> None:
    path = tmp_path / "fuzz.toml"
    path.write_text(text, encoding="utf-8", errors="surrogatepass")
    try:
        load_settings(AgentSettings, path)
    except ConfigError as exc:
        assert str(exc)


toml_text = st.lists(st.sampled_from([
    "[zenoh]", "[safety]", "[serial]", "[control]", "[geometry]", "[[robots]]", "[a.b]",
    "robot_id = ", "fleet = ", "connect = ", "mode = ", "cmd_ttl_ms = ", "=", "\"", "'",
    "[", "]", "{", "}", "1", "-1", "1e400", "nan", "inf", "true", "\"x\"", "[1, \"a\"]",
    "\n", " ", "#", "\\u0000", "é", "\x00",
]), max_size=30).map("".join)


@FUZZ
@given(text=toml_text)
def test_config_refuses_random_toml_like_text(tmp_path: Path, text: str) -> None:
    _load(tmp_path, text)


def _toml_scalar(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else ("nan" if math.isnan(value) else
                                                         ("inf" if value > 0 else "-inf"))
    if isinstance(value, list):
        return "[" + ", ".join(_toml_scalar(v) for v in value) + "]"
    return json.dumps(value)


def _real_keys() -> list[tuple[str | None, str]]:
    keys: list[tuple[str | None, str]] = []
    for name, info in AgentSettings.model_fields.items():
        sub = info.annotation
        if isinstance(sub, type) and hasattr(sub, "model_fields"):
            keys.extend((name, k) for k in sub.model_fields)
        else:
            keys.append((None, name))
    return keys


REAL_KEYS = _real_keys()
toml_values = st.none() | st.booleans() | st.integers(-2**63, 2**63 - 1) | st.floats() | \
    st.text(max_size=40) | st.lists(st.integers(-5, 5) | st.text(max_size=5), max_size=3)


@FUZZ
@given(entries=st.lists(st.tuples(st.sampled_from(REAL_KEYS), toml_values), max_size=6))
def test_config_refuses_bad_values_for_real_keys(tmp_path: Path,
                                                 entries: list[tuple[Any, Any]]) -> None:
    top: dict[str, Any] = {}
    sections: dict[str, dict[str, Any]] = {}
    for (section, key), value in entries:
        if value is None:
            continue
        (top if section is None else sections.setdefault(section, {}))[key] = value
    lines = [f"{k} = {_toml_scalar(v)}" for k, v in top.items()]
    for section, values in sections.items():
        lines.append(f"[{section}]")
        lines.extend(f"{k} = {_toml_scalar(v)}" for k, v in values.items())
    _load(tmp_path, "\n".join(lines) + "\n")


# -- live: a convoy under garbage -----------------------------------------------------------


@pytest.mark.integration
@pytest.mark.timeout(150)
def test_running_convoy_refuses_garbage_and_keeps_tracking(tmp_path: Path) -> None:
    from convoy_runtime.tools.bench.fault_convoy import FLEET, FaultConvoy
    from protocols.keys import fleet_key, robot_key
    from protocols.messages import RobotState

    rnd = random.Random(7)
    with FaultConvoy(out_dir=tmp_path) as convoy:
        assert convoy.bus is not None and convoy.runner is not None
        before = convoy.statuses()
        bus_before = {rid: sum(v for k, v in st.rejected.items() if k.startswith("bus:"))
                      for rid, st in before.items()}
        serial_before = {rid: sum(v for k, v in st.rejected.items() if k.startswith("serial:"))
                         for rid, st in before.items()}
        # Every key an agent subscribes to: the fleet's topology and operator keys, its
        # predecessor's pose, its correction and (the leader) its cmd key.
        keys = [fleet_key(FLEET, "topology"), fleet_key(FLEET, "operator")]
        for rid in convoy.robot_ids:
            keys += [robot_key(FLEET, rid, "pose"), robot_key(FLEET, rid, "correction"),
                     robot_key(FLEET, rid, "cmd")]
        t0 = time.monotonic()
        end = t0 + 6.0
        sent = 0
        while time.monotonic() < end:
            for key in keys:
                payload = (rnd.randbytes(rnd.randint(0, 300)) if rnd.random() < 0.5 else
                           json.dumps({"schema_version": 1, "x": rnd.random()}).encode())
                convoy.bus.put_raw(key, payload)
                sent += 1
            for rid in convoy.robot_ids:
                # Noise between the board's frames, as a bad cable would add; a 0x00 ends it.
                convoy.runner.arduino(rid).inject_line_noise(
                    bytes(rnd.randrange(1, 256) for _ in range(rnd.randint(1, 40))) + b"\x00")
            time.sleep(0.05)
        time.sleep(1.0)
        after = convoy.statuses()
        assert set(after) == set(convoy.robot_ids), "a robot stopped reporting"
        for rid in convoy.robot_ids:
            assert convoy.agents[rid].alive, f"{rid}'s agent died"
            st = after[rid]
            bus_now = sum(v for k, v in st.rejected.items() if k.startswith("bus:"))
            serial_now = sum(v for k, v in st.rejected.items() if k.startswith("serial:"))
            assert bus_now > bus_before.get(rid, 0), f"{rid} counted no bus rejection: {st}"
            assert serial_now > serial_before.get(rid, 0), f"{rid} counted no serial rejection"
            assert st.state is RobotState.RUNNING, f"{rid} is {st.state}: {st.faults}"
        assert sent > 100
        assert convoy.wait_tracking(since_s=time.monotonic() - 1.0, timeout_s=5.0)
        gap = convoy.min_gap_m(t0, time.monotonic())
        assert gap is not None and gap >= 0.15
