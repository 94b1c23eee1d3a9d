"""Bounded numbers (``protocols/messages.py``, physical ranges; ``docs/safety.md``, bounded
inputs): a number outside its range is rejected on decode and counted under a label that
names the field, and no message that passes the models makes the follower's control core or
the topology's path code raise, however extreme its finite values."""

from __future__ import annotations

import json
import math
import threading
import time
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from convoy_runtime.engine.bus.memory import MemoryBus, MemoryNetwork
from convoy_runtime.engine.config import AgentSettings
from convoy_runtime.engine.manoeuvre import nearest_on_path
from protocols import messages as m
from protocols.codec import decode
from protocols.errors import DecodeError
from protocols.keys import robot_key
from tests.conftest import wait_until

pytestmark = pytest.mark.timeout(300)

# Finite values of every size: the limits and just past them, the extremes of a float64
# (1e308 overflowed a square at nearest_on_path), subnormals, and anything else.
LIMITS = (m.POSITION_LIMIT_M, m.SPEED_LIMIT_MPS, m.YAW_RATE_LIMIT_RADPS, m.ANGLE_LIMIT_RAD,
          m.COVARIANCE_LIMIT)
EXTREMES = [0.0, 5e-324, 1e-300, 1e155, 1e308, 1.7976931348623157e308,
            *LIMITS, *(math.nextafter(x, math.inf) for x in LIMITS)]
extreme = (st.sampled_from(EXTREMES + [-x for x in EXTREMES])
           | st.floats(allow_nan=False, allow_infinity=False)
           | st.floats(-20_000.0, 20_000.0))
DAY_NS = 86_400 * 10**9
PERIOD_NS = 50_000_000
"""A predecessor's poses come 50 ms apart: its path is sampled at every one of them."""
# Offsets from the time the sample is sent: the usual (a 20 Hz stream, which a test adds on
# top), anything within two days, and the ends of the stamp's range.
stamp_offsets = (st.just(0) | st.integers(-2 * DAY_NS, 2 * DAY_NS)
                 | st.sampled_from([-(2**62), 2**62, -DAY_NS - 10**9, DAY_NS - 10**9]))


@st.composite
def pose_payloads(draw: st.DrawFn) -> dict[str, Any]:
    """A PoseEstimate as JSON, each number extreme or ordinary (with a reference or not)."""
    ordinary = st.floats(-5.0, 5.0)

    def number() -> float:
        # One number in four extreme: a sample with a single huge field must come by often.
        return draw(extreme if draw(st.integers(0, 3)) == 0 else ordinary)

    payload: dict[str, Any] = {
        "stamp_ns": draw(stamp_offsets), "seq": draw(st.integers(0, 2**32 - 1)), "sender": "r0",
        "pose": {"x_m": number(), "y_m": number(), "yaw_rad": number()},
        "twist": {"v_mps": number(), "omega_radps": number()},
        "covariance": ([abs(number()) for _ in range(9)] if draw(st.integers(0, 3)) == 0
                       else [1e-4, 0.0, 0.0, 0.0, 1e-4, 0.0, 0.0, 0.0, 1e-4]),
    }
    if draw(st.booleans()):
        payload["reference"] = {"pose": {"x_m": number(), "y_m": number(), "yaw_rad": number()},
                                "twist": {"v_mps": number(), "omega_radps": number()}}
    return payload


def _out_of_range(payload: dict[str, Any]) -> set[str]:
    """The fields of ``payload`` outside the ranges of protocols.messages (its leaf names)."""
    limits = {"x_m": m.POSITION_LIMIT_M, "y_m": m.POSITION_LIMIT_M,
              "yaw_rad": m.ANGLE_LIMIT_RAD, "v_mps": m.SPEED_LIMIT_MPS,
              "omega_radps": m.YAW_RATE_LIMIT_RADPS}
    bad: set[str] = set()

    def walk(node: Any) -> None:
        for name, value in node.items():
            if isinstance(value, dict):
                walk(value)
            elif name in limits and abs(value) > limits[name]:
                bad.add(name)

    walk({k: v for k, v in payload.items() if k in {"pose", "twist", "reference"}})
    if any(abs(c) > m.COVARIANCE_LIMIT for c in payload["covariance"]):
        bad.add("covariance")
    return bad


@given(payload=pose_payloads())
def test_an_out_of_range_number_is_refused_naming_its_field(payload: dict[str, Any]) -> None:
    payload["stamp_ns"] = time.time_ns()
    raw = json.dumps(payload).encode()
    bad = _out_of_range(payload)
    if not bad:
        msg = decode(raw, m.PoseEstimate)
        assert msg.pose.x_m == payload["pose"]["x_m"]
        return
    with pytest.raises(DecodeError) as info:
        decode(raw, m.PoseEstimate)
    assert info.value.reason.startswith("range:")
    assert info.value.reason.removeprefix("range:") in bad
    assert info.value.reason.removeprefix("range:") in str(info.value)


@pytest.mark.parametrize(("msg_type", "payload", "field"), [
    (m.VelocityCommand, {"v_mps": 5.0, "omega_radps": 0.0}, "v_mps"),
    (m.VelocityCommand, {"v_mps": 0.1, "omega_radps": -1e308}, "omega_radps"),
    (m.MapCorrection, {"map_from_odom": {"x_m": 1e155}}, "x_m"),
    (m.ConvoyTopology, {"version": 2**70}, "version"),
    (m.ConvoyTopology, {"version": 1, "pull_out_m": {"r2": 1e9}}, "pull_out_m"),
    (m.GoalList, {"goals": [{"name": "A", "x_m": 0.0, "y_m": -2e4}]}, "y_m"),
    (m.RobotStatus, {"robot_id": "r1", "role": "leader", "state": "READY",
                     "link_ages_s": {"arduino": -1e300}}, "link_ages_s"),
    (m.Path, {"poses": [{"x_m": 0.0, "yaw_rad": 7.0}]}, "yaw_rad"),
    (m.Odometry, {"pose": {}, "left_m": 1e200}, "left_m"),
    (m.SimEvent, {"kind": "started", "sim_time_s": -1.0}, "sim_time_s"),
])
def test_every_model_bounds_its_numbers(msg_type: type[m.Message], payload: dict[str, Any],
                                        field: str) -> None:
    with pytest.raises(DecodeError) as info:
        decode(json.dumps(payload).encode(), msg_type)
    assert info.value.reason == f"range:{field}"


def test_every_float_field_of_every_model_has_a_range() -> None:
    unbounded = []
    for model in m.MESSAGE_TYPES:
        # The schema holds the nested models too ($defs): Pose2D, Twist2D, Goal, ...
        for name, prop in _float_properties(model.model_json_schema(mode="validation")):
            bounded = "const" in prop or "enum" in prop or (
                {"minimum", "exclusiveMinimum"} & prop.keys()
                and {"maximum", "exclusiveMaximum"} & prop.keys())
            if not bounded:
                unbounded.append(f"{model.__name__}.{name}")
    assert not unbounded, unbounded


def _float_properties(schema: dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
    """Every number or integer of a JSON schema (nested models, items, values), by name."""
    out: list[tuple[str, dict[str, Any]]] = []

    def walk(name: str, node: Any) -> None:
        if isinstance(node, dict):
            if node.get("type") in {"number", "integer"}:
                out.append((name, node))
            for key, sub in node.items():
                if key == "properties":
                    for prop, sub_schema in sub.items():
                        walk(prop, sub_schema)
                elif key in {"items", "additionalProperties", "anyOf", "prefixItems", "$defs"}:
                    walk(name, sub)
        elif isinstance(node, list):
            for sub in node:
                walk(name, sub)

    walk("", schema)
    return out


# ------------------------------------------------------------------------ through the follower


def _follower(net: MemoryNetwork) -> tuple[Any, Any, list[tuple[str, BaseException]]]:
    from robots.agent_bus import AgentBus
    from robots.follower import FollowerRole

    crashes: list[tuple[str, BaseException]] = []
    bus = MemoryBus("r1", net)
    settings = AgentSettings.model_validate({"fleet": "lab", "robot_id": "r1"})
    follower = FollowerRole(settings, AgentBus(bus, lambda where, exc: crashes.append(
        (where, exc))), lambda stamp_ns, arrival_ns: None)
    # r1 joins behind r0: it measures the gap on r0's path (the code path of the crash).
    follower.apply_topology(m.ConvoyTopology(
        version=1, columns=(m.Column(robots=("r0", "r1")),),
        modes={"r1": m.TopologyMode.JOINING}))
    assert wait_until(lambda: follower.core.backfilled, timeout_s=5.0)
    return follower, bus, crashes


@given(payloads=st.lists(pose_payloads(), min_size=2, max_size=6),
       own=st.tuples(st.floats(-m.POSITION_LIMIT_M, m.POSITION_LIMIT_M),
                     st.floats(-m.POSITION_LIMIT_M, m.POSITION_LIMIT_M),
                     st.floats(-m.ANGLE_LIMIT_RAD, m.ANGLE_LIMIT_RAD),
                     st.floats(-m.SPEED_LIMIT_MPS, m.SPEED_LIMIT_MPS)))
def test_no_pose_that_passes_the_models_makes_the_follower_raise(
        payloads: list[dict[str, Any]], own: tuple[float, float, float, float]) -> None:
    net = MemoryNetwork()
    follower, bus, crashes = _follower(net)
    sender = MemoryBus("r0", net)
    key = robot_key("lab", "r0", "pose")
    start_ns = time.time_ns() - len(payloads) * PERIOD_NS
    for i, sample in enumerate(payloads):
        # The stamp: a 20 Hz stream ending now, shifted by the drawn offset.
        now_ns = time.time_ns()
        stamp_ns = max(0, min(2**63 - 1, start_ns + i * PERIOD_NS + sample["stamp_ns"]))
        payload = {**sample, "stamp_ns": stamp_ns}
        out_of_range = _out_of_range(payload)
        stale = abs(payload["stamp_ns"] - now_ns) > DAY_NS
        before = bus.stats.snapshot()
        sender.put_raw(key, json.dumps(payload).encode())
        after = bus.stats.snapshot()
        grown = {label for label in after if after[label] > before.get(label, 0)}
        if out_of_range:
            assert len(grown) == 1 and grown <= {f"pose:range:{f}" for f in out_of_range}, grown
        elif stale and abs(payload["stamp_ns"] - now_ns) > DAY_NS + 10**9:
            assert grown == {"pose:range:stamp_ns"}
        elif not stale:
            assert not grown
    x, y, yaw, v = own
    now_mono_ns = time.monotonic_ns()
    for k in range(3):
        # Each tick as the agent runs it (measuring on the path, then the law and the guard).
        follower.core._next_measure_s = -math.inf
        follower.command(m.Pose2D(x_m=x, y_m=y, yaw_rad=yaw), m.Twist2D(v_mps=v),
                         extra_gap_m=0.1, now_mono_ns=now_mono_ns + k * 50_000_000)
        t_s = follower._clock.to_remote_s(now_mono_ns)
        if t_s is not None and len(follower.core.controller.history) >= 1:
            nearest_on_path(follower.core.controller.history, x, y, t_s)
    assert not crashes
    follower.close()
    sender.close()
    bus.close()


def test_the_reproduced_crash_is_rejected_and_counted() -> None:
    """x_m = 1e308 on the predecessor's pose, while the follower measures its new path."""
    net = MemoryNetwork()
    follower, bus, crashes = _follower(net)
    sender = MemoryBus("r0", net)
    key = robot_key("lab", "r0", "pose")
    start_ns = time.time_ns() - 4 * PERIOD_NS
    for i, x in enumerate((0.0, 0.1, 1e308, 0.3)):
        sender.put_raw(key, json.dumps({"sender": "r0", "seq": i,
                                        "stamp_ns": start_ns + i * PERIOD_NS,
                                        "pose": {"x_m": x, "y_m": 0.0}}).encode())
    # Refused and counted, nothing else: once by each subscription of the pose key (the
    # predecessor's, and the guard's view of every robot body).
    snap = bus.stats.snapshot()
    assert set(snap) == {"pose:range:x_m"} and snap["pose:range:x_m"] >= 1
    follower.core._next_measure_s = -math.inf
    follower.command(m.Pose2D(x_m=-1.0), m.Twist2D(), extra_gap_m=0.0,
                     now_mono_ns=time.monotonic_ns())
    assert not crashes
    follower.close()


def test_a_message_stamped_a_day_away_is_refused_by_a_robot_but_not_by_the_codec() -> None:
    net = MemoryNetwork()
    follower, bus, _ = _follower(net)
    old_ns = time.time_ns() - 2 * DAY_NS
    payload = json.dumps({"sender": "r0", "stamp_ns": old_ns, "pose": {"x_m": 1.0}}).encode()
    assert decode(payload, m.PoseEstimate).stamp_ns == old_ns  # a recording keeps its stamps
    got = threading.Event()
    follower._on_pose = lambda stamp_ns, arrival_ns: got.set()
    MemoryBus("r0", net).put_raw(robot_key("lab", "r0", "pose"), payload)
    # Refused and counted, nothing else: once by each subscription of the pose key (the
    # predecessor's, and the guard's view of every robot body).
    snap = bus.stats.snapshot()
    assert set(snap) == {"pose:range:stamp_ns"} and snap["pose:range:stamp_ns"] >= 1
    assert not got.is_set()
    follower.close()
