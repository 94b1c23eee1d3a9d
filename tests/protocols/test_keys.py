"""The key space: construct/parse round trips, id validation, version isolation, QoS table."""

from __future__ import annotations

import pytest
import zenoh
from hypothesis import assume, given
from hypothesis import strategies as st

from protocols import keys
from protocols.errors import KeySpaceError
from protocols.keys import Congestion, Priority, Reliability

pytestmark = pytest.mark.timeout(60)

valid_ids = st.from_regex(r"[A-Za-z0-9_][A-Za-z0-9_-]{0,31}", fullmatch=True)
robot_ids = valid_ids.filter(lambda s: s not in {"offboard", "world", "sim", "topology",
                                                 "operator", "goals", "goal_status", "plan",
                                                 "map"})


@given(fleet=valid_ids, robot=robot_ids, subject=st.sampled_from(sorted(keys.ROBOT_SUBJECTS)))
def test_robot_keys_round_trip(fleet: str, robot: str, subject: str) -> None:
    key = keys.robot_key(fleet, robot, subject)
    assert key == f"convoy/@v1/{fleet}/{robot}/{subject}"
    zenoh.KeyExpr(key)
    parsed = keys.parse_key(key)
    assert parsed == keys.ParsedKey(fleet=fleet, subject=subject, robot=robot)
    assert parsed.spec is keys.ROBOT_SUBJECTS[subject]
    assert zenoh.KeyExpr(keys.robot_wildcard(fleet, subject)).intersects(zenoh.KeyExpr(key))
    assert zenoh.KeyExpr(keys.fleet_wildcard(fleet)).intersects(zenoh.KeyExpr(key))


@given(fleet=valid_ids, subject=st.sampled_from(sorted(keys.FLEET_SUBJECTS)))
def test_fleet_keys_round_trip(fleet: str, subject: str) -> None:
    key = keys.fleet_key(fleet, subject)
    assert key == f"convoy/@v1/{fleet}/{subject}"
    zenoh.KeyExpr(key)
    parsed = keys.parse_key(key)
    assert parsed == keys.ParsedKey(fleet=fleet, subject=subject)
    assert parsed.spec is keys.FLEET_SUBJECTS[subject]


@given(fleet=valid_ids, robot=robot_ids)
def test_sim_keys_round_trip(fleet: str, robot: str) -> None:
    truth = keys.sim_truth_key(fleet, robot)
    assert truth == f"convoy/@v1/{fleet}/sim/truth/{robot}"
    assert keys.parse_key(truth) == keys.ParsedKey(fleet, "sim/truth", robot)
    assert keys.parse_key(truth).spec is keys.SIM_SUBJECTS["truth"]
    events = keys.sim_events_key(fleet)
    assert keys.parse_key(events) == keys.ParsedKey(fleet, "sim/events")
    assert keys.parse_key(events).spec is keys.SIM_SUBJECTS["events"]
    control = keys.sim_control_key(fleet)
    assert keys.parse_key(control) == keys.ParsedKey(fleet, "sim/control")
    assert keys.parse_key(control).spec is keys.SIM_SUBJECTS["control"]
    for key in (truth, events, control):
        zenoh.KeyExpr(key)


@given(fleet=valid_ids, a=robot_ids, b=robot_ids,
       subject=st.sampled_from(sorted(keys.ROBOT_SUBJECTS)))
def test_keys_of_different_robots_are_disjoint(fleet: str, a: str, b: str, subject: str) -> None:
    assume(a != b)
    ka = zenoh.KeyExpr(keys.robot_key(fleet, a, subject))
    kb = zenoh.KeyExpr(keys.robot_key(fleet, b, subject))
    assert not ka.intersects(kb)


BAD_IDS = ["", "*", "**", "$*", "r$1", "a/b", "@v1", "r@1", "#1", "r#", "r?", "a b", " r1",
           "r1 ", "r1\n", "-r1", "r" * 33, "é", "r1\x00", "r.1", "r:1"]


@pytest.mark.parametrize("bad", BAD_IDS)
def test_invalid_ids_are_refused_everywhere(bad: str) -> None:
    with pytest.raises(KeySpaceError):
        keys.validate_id(bad)
    with pytest.raises(KeySpaceError):
        keys.robot_key("lab", bad, "pose")
    with pytest.raises(KeySpaceError):
        keys.robot_key(bad, "r1", "pose")
    with pytest.raises(KeySpaceError):
        keys.fleet_key(bad, "topology")
    with pytest.raises(KeySpaceError):
        keys.sim_truth_key("lab", bad)
    for fleet_only in (keys.fleet_wildcard, keys.sim_events_key, keys.sim_control_key):
        with pytest.raises(KeySpaceError):
            fleet_only(bad)
    with pytest.raises(KeySpaceError):
        keys.robot_wildcard(bad, "pose")


def test_longest_id_is_valid() -> None:
    assert keys.validate_id("r" * 32) == "r" * 32
    assert keys.validate_id("_a-b") == "_a-b"


@pytest.mark.parametrize("reserved", ["offboard", "world", "sim", "topology", "map", "plan",
                                      "goals", "goal_status", "operator"])
def test_reserved_robot_ids_are_refused(reserved: str) -> None:
    with pytest.raises(KeySpaceError, match="reserved"):
        keys.validate_id(reserved, what="robot id")
    with pytest.raises(KeySpaceError):
        keys.robot_key("lab", reserved, "alive")
    # A fleet may be called so: only robot ids collide with fleet subjects.
    assert keys.validate_id(reserved, what="fleet id") == reserved


def test_ids_must_be_strings() -> None:
    with pytest.raises(KeySpaceError):
        keys.validate_id(7)  # type: ignore[arg-type]


def test_unknown_subjects_are_refused() -> None:
    with pytest.raises(KeySpaceError, match="unknown robot subject"):
        keys.robot_key("lab", "r1", "velocity")
    with pytest.raises(KeySpaceError, match="unknown fleet subject"):
        keys.fleet_key("lab", "pose")
    with pytest.raises(KeySpaceError, match=r"unknown robot subject 'nope'; known: \[.*'pose'"):
        keys.robot_wildcard("lab", "nope")


@pytest.mark.parametrize("key", [
    "", "convoy", "convoy/@v1", "convoy/@v1/lab", "convoy/@v2/lab/r1/pose", "other/@v1/lab/r1/pose",
    "convoy/v1/lab/r1/pose", "convoy/@v1/lab/r1/velocity", "convoy/@v1/lab/r1/pose/extra",
    "convoy/@v1/lab/sim/truth", "convoy/@v1/lab/sim/nope", "convoy/@v1/lab/sim/truth/a/b",
    "convoy/@v1/l*b/r1/pose", "convoy/@v1/lab/*/pose", "convoy/@v1/lab/offboard/pose",
    "convoy/@v1/lab/unknown",
])
def test_keys_outside_the_key_space_do_not_parse(key: str) -> None:
    with pytest.raises(KeySpaceError):
        keys.parse_key(key)


# ------------------------------------------------------------------------------ versioning


def test_the_version_chunk_is_verbatim() -> None:
    concrete = zenoh.KeyExpr(keys.robot_key("lab", "r1", "pose"))
    for other_version in ("convoy/*/lab/r1/pose", "convoy/*/lab/*/pose", "convoy/**",
                          "convoy/*/**", "**", "**/pose", "convoy/@v2/**"):
        assert not zenoh.KeyExpr(other_version).intersects(concrete), other_version
    for same_version in ("convoy/@v1/**", "convoy/@v1/lab/*/pose", keys.fleet_wildcard("lab")):
        assert zenoh.KeyExpr(same_version).intersects(concrete), same_version


def test_wildcards_of_one_fleet_do_not_match_another() -> None:
    other = zenoh.KeyExpr(keys.robot_key("other", "r1", "pose"))
    assert not zenoh.KeyExpr(keys.fleet_wildcard("lab")).intersects(other)
    assert not zenoh.KeyExpr(keys.robot_wildcard("lab", "pose")).intersects(other)


# ------------------------------------------------------------------------------ QoS


def test_scans_are_best_effort_and_never_block() -> None:
    qos = keys.qos_for(keys.robot_key("lab", "r0", "scan"))
    assert qos.reliability is Reliability.BEST_EFFORT
    assert qos.congestion is Congestion.DROP
    assert qos.priority > Priority.DATA  # larger number, lower priority
    assert keys.qos_for(keys.fleet_key("lab", "map")) == qos


def test_commands_are_reliable_express_real_time() -> None:
    qos = keys.qos_for(keys.robot_key("lab", "r1", "cmd"))
    assert qos == keys.QoS(Reliability.RELIABLE, Priority.REAL_TIME, Congestion.DROP,
                           express=True)
    for subject in ("topology", "operator"):
        assert keys.qos_for(keys.fleet_key("lab", subject)) == keys.QOS_CONTROL


def test_qos_for_returns_the_table_row_of_every_key() -> None:
    for subject, spec in keys.ROBOT_SUBJECTS.items():
        assert keys.qos_for(keys.robot_key("lab", "r1", subject)) == spec.qos
    for subject, spec in keys.FLEET_SUBJECTS.items():
        assert keys.qos_for(keys.fleet_key("lab", subject)) == spec.qos
    assert keys.qos_for(keys.sim_truth_key("lab", "r1")) == keys.SIM_SUBJECTS["truth"].qos
    assert keys.qos_for(keys.sim_control_key("lab")) == keys.SIM_SUBJECTS["control"].qos
    with pytest.raises(KeySpaceError):
        keys.qos_for("elsewhere/r1/pose")


def test_priorities_match_zenoh() -> None:
    for priority in Priority:
        assert int(getattr(zenoh.Priority, priority.name)) == int(priority)


def test_the_table_lists_every_key_once() -> None:
    subjects = [(spec.scope, spec.subject) for spec in keys.KEYS]
    assert len(subjects) == len(set(subjects))
    for spec in keys.KEYS:
        assert spec.publisher and spec.subscribers and spec.rate


def test_robot_of_names_the_robot_and_never_raises() -> None:
    assert keys.robot_of(keys.robot_key("lab", "r3", "alive")) == "r3"
    assert keys.robot_of(keys.sim_truth_key("lab", "r2")) == "r2"
    # Tokens of the world and the offboard service match a */alive wildcard too.
    assert keys.robot_of("convoy/@v1/lab/world/alive") is None
    assert keys.robot_of(keys.fleet_key("lab", "topology")) is None
    assert keys.robot_of("not/a/key") is None
