"""The key space, as a spec: construct/parse pairs and the table of every key with its QoS.

Every key lives under ``convoy/@v1/<fleet>/``. ``@v1`` is a Zenoh *verbatim* chunk: ``*`` and
``**`` never match it, so a wildcard subscriber of one protocol version never receives another
version's data.

Per-robot keys::

    convoy/@v1/<fleet>/<robot>/<subject>        subject in ROBOT_SUBJECTS

Fleet keys::

    convoy/@v1/<fleet>/<subject>                subject in FLEET_SUBJECTS
    convoy/@v1/<fleet>/sim/truth/<robot>        simulation only
    convoy/@v1/<fleet>/sim/events               simulation only

Ids (fleet and robot) are 1..32 characters of ``[A-Za-z0-9_-]``, not starting with ``-``;
that excludes every Zenoh special character (``* $ / @ # ? ...``) and every subject name of the
fleet level is reserved, so a robot can never be called ``topology``.

The table :data:`KEYS` is the single source for the written spec (``protocols/README.md``),
for the bus's per-key QoS and for the router's access-control rules.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from enum import IntEnum, StrEnum

from protocols.errors import KeySpaceError

PREFIX = "convoy"
VERSION_CHUNK = "@v1"
ROOT = f"{PREFIX}/{VERSION_CHUNK}"

_ID_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_-]{0,31}$")


class Reliability(StrEnum):
    """Transport reliability."""

    RELIABLE = "reliable"
    BEST_EFFORT = "best_effort"


class Congestion(StrEnum):
    """What a publisher does when the transport queue is full."""

    DROP = "drop"
    BLOCK = "block"


class Priority(IntEnum):
    """Zenoh priorities (1 highest); the same numbers as ``zenoh.Priority``."""

    REAL_TIME = 1
    INTERACTIVE_HIGH = 2
    INTERACTIVE_LOW = 3
    DATA_HIGH = 4
    DATA = 5
    DATA_LOW = 6
    BACKGROUND = 7


@dataclass(frozen=True, slots=True)
class QoS:
    """Quality of service for one key."""

    reliability: Reliability = Reliability.RELIABLE
    priority: Priority = Priority.DATA
    congestion: Congestion = Congestion.DROP
    express: bool = False


QOS_CONTROL = QoS(Reliability.RELIABLE, Priority.REAL_TIME, Congestion.DROP, express=True)
"""Commands, operator actions, topology: reliable, highest priority, never queued behind data."""
QOS_STATE = QoS(Reliability.RELIABLE, Priority.INTERACTIVE_HIGH, Congestion.DROP, express=True)
"""Poses: the follower's control input; latest wins, so a full queue drops rather than delays."""
QOS_TELEMETRY = QoS(Reliability.RELIABLE, Priority.DATA, Congestion.DROP)
"""Status, odometry, goals, plans."""
QOS_BULK = QoS(Reliability.BEST_EFFORT, Priority.DATA_LOW, Congestion.DROP)
"""Scans, maps, camera frames: big, frequent, and worthless when late."""


@dataclass(frozen=True, slots=True)
class KeySpec:
    """One row of the key-space table."""

    subject: str
    scope: str  # "robot" | "fleet" | "sim"
    payload: str  # message KIND (protocols.messages), or "liveliness" / "queryable"
    rate: str
    qos: QoS
    publisher: str
    subscribers: str


ROBOT_SUBJECTS: dict[str, KeySpec] = {
    spec.subject: spec
    for spec in (
        KeySpec("pose", "robot", "pose", "20 Hz", QOS_STATE, "every agent",
                "every follower (its guard; its own follower tracks it), status, record, viz, "
                "offboard (leader)"),
        KeySpec("odom", "robot", "odom", "20 Hz", QOS_TELEMETRY, "every agent",
                "offboard (leader), record"),
        KeySpec("scan", "robot", "scan", "10 Hz", QOS_BULK, "leader agent",
                "offboard mapper, record, viz"),
        KeySpec("camera", "robot", "camera", "2 Hz ([camera] rate_hz)", QOS_BULK,
                "camera agent (the last follower)", "viz, record"),
        KeySpec("cmd", "robot", "cmd", "10-20 Hz while driven", QOS_CONTROL,
                "offboard planner / operator", "that robot's agent"),
        KeySpec("status", "robot", "status", "2 Hz and on change", QOS_TELEMETRY, "every agent",
                "status, demo, record, viz"),
        KeySpec("correction", "robot", "correction", "10 Hz (scan rate)", QOS_STATE,
                "offboard mapper", "leader agent"),
        KeySpec("alive", "robot", "liveliness", "token", QOS_CONTROL, "every agent",
                "status, demo, topology manager"),
        KeySpec("history", "robot", "queryable", "on request", QOS_TELEMETRY, "every agent",
                "a late-joining follower"),
        KeySpec("settled", "robot", "topology_request", "every 2 s once a manoeuvre is done",
                QOS_CONTROL, "every agent (a joining or leaving follower)",
                "topology authority"),
    )
}

OWN_SUBJECTS: frozenset[str] = frozenset(
    {"pose", "odom", "scan", "camera", "status", "history", "settled"})
"""Per-robot subjects that only the robot itself publishes: a message on one of them names that
robot as its ``sender`` (the bus rejects any other, see ``protocols/README.md``). The others
(``cmd``, ``correction``) are addressed *to* the robot; ``alive`` is a token without payload."""

FLEET_SUBJECTS: dict[str, KeySpec] = {
    spec.subject: spec
    for spec in (
        KeySpec("topology", "fleet", "topology", "on change and 1 Hz", QOS_CONTROL,
                "topology authority (offboard, demo, operator)", "every agent, status"),
        KeySpec("topology/request", "fleet", "topology_request", "on demand", QOS_CONTROL,
                "operator (convoy join / leave / split / merge)", "topology authority"),
        KeySpec("operator", "fleet", "operator", "on demand", QOS_CONTROL,
                "operator (convoy estop / resume / pose), topology authority (offboard: resume_inputs)",
                "every agent"),
        KeySpec("goals", "fleet", "goals", "on change", QOS_CONTROL, "operator (convoy goal)",
                "offboard planner"),
        KeySpec("goal_status", "fleet", "goal_status", "on change", QOS_TELEMETRY,
                "offboard planner", "operator, demo, record"),
        KeySpec("plan", "fleet", "plan", "≥ 1 Hz", QOS_TELEMETRY, "offboard planner",
                "leader agent, viz, record"),
        KeySpec("map", "fleet", "map", "~1 Hz", QOS_BULK, "offboard mapper",
                "viz, record, planner"),
        KeySpec("offboard/alive", "fleet", "liveliness", "token", QOS_CONTROL,
                "offboard service", "status, leader agent"),
        KeySpec("offboard/map_save", "fleet", "queryable", "on request", QOS_CONTROL,
                "offboard service", "operator (convoy map save), demo"),
        KeySpec("world/alive", "fleet", "liveliness", "token", QOS_CONTROL, "world simulator",
                "demo"),
    )
}

SIM_SUBJECTS: dict[str, KeySpec] = {
    "truth": KeySpec("sim/truth/<robot>", "sim", "truth", "50 Hz", QOS_TELEMETRY,
                     "world simulator", "demo, record, bench"),
    "events": KeySpec("sim/events", "sim", "sim_event", "on event", QOS_TELEMETRY,
                      "world simulator", "demo, record"),
    "control": KeySpec("sim/control", "sim", "sim_control", "on demand", QOS_CONTROL,
                       "tests, fault benchmark", "world simulator"),
}

KEYS: tuple[KeySpec, ...] = (
    *ROBOT_SUBJECTS.values(),
    *FLEET_SUBJECTS.values(),
    *SIM_SUBJECTS.values(),
)
"""Every key of the protocol."""

_RESERVED_IDS = {s.split("/")[0] for s in FLEET_SUBJECTS} | {"sim"}


def validate_id(value: str, *, what: str = "id") -> str:
    """Return ``value`` if it is a valid fleet or robot id, else raise :class:`KeySpaceError`."""
    if not isinstance(value, str) or not _ID_RE.fullmatch(value):
        raise KeySpaceError(
            f"invalid {what} {value!r}: use 1-32 characters of A-Z a-z 0-9 _ - "
            "(no '*', '$', '/', '@', '#', '?', spaces), not starting with '-'"
        )
    if what == "robot id" and value in _RESERVED_IDS:
        raise KeySpaceError(f"invalid robot id {value!r}: the name is reserved for a fleet key")
    return value


def _checked(key: str) -> str:
    # zenoh's own parser is the authority on key-expression syntax; import lazily so that
    # pure-data users (firmware tools, docs) do not need the native module loaded.
    import zenoh

    try:
        zenoh.KeyExpr(key)
    except zenoh.ZError as exc:  # pragma: no cover - ids are validated first
        raise KeySpaceError(f"{key!r} is not a valid Zenoh key expression: {exc}") from None
    return key


def _fleet_root(fleet: str) -> str:
    """``convoy/@v1/<fleet>``, once the fleet id is checked."""
    return f"{ROOT}/{validate_id(fleet, what='fleet id')}"


def _known(subject: str, subjects: dict[str, KeySpec], what: str) -> str:
    if subject not in subjects:
        raise KeySpaceError(f"unknown {what} subject {subject!r}; known: {sorted(subjects)}")
    return subject


def robot_key(fleet: str, robot: str, subject: str) -> str:
    """The key of a per-robot subject, e.g. ``convoy/@v1/lab/r1/pose``."""
    root = _fleet_root(fleet)
    robot = validate_id(robot, what="robot id")
    return _checked(f"{root}/{robot}/{_known(subject, ROBOT_SUBJECTS, 'robot')}")


def fleet_key(fleet: str, subject: str) -> str:
    """The key of a fleet-level subject, e.g. ``convoy/@v1/lab/topology``."""
    return _checked(f"{_fleet_root(fleet)}/{_known(subject, FLEET_SUBJECTS, 'fleet')}")


def sim_truth_key(fleet: str, robot: str) -> str:
    """Simulation-only ground truth of one robot."""
    root = _fleet_root(fleet)
    return _checked(f"{root}/sim/truth/{validate_id(robot, what='robot id')}")


def sim_events_key(fleet: str) -> str:
    """Simulation-only collision and lifecycle events."""
    return _checked(f"{_fleet_root(fleet)}/sim/events")


def sim_control_key(fleet: str) -> str:
    """Simulation-only fault injection orders to the world simulator."""
    return _checked(f"{_fleet_root(fleet)}/sim/control")


def robot_wildcard(fleet: str, subject: str) -> str:
    """A key expression matching ``subject`` of every robot of the fleet."""
    return _checked(f"{_fleet_root(fleet)}/*/{_known(subject, ROBOT_SUBJECTS, 'robot')}")


def fleet_wildcard(fleet: str) -> str:
    """A key expression matching every key of the fleet."""
    return _checked(f"{_fleet_root(fleet)}/**")


@dataclass(frozen=True, slots=True)
class ParsedKey:
    """A key taken apart: ``robot`` is ``None`` for fleet-level keys."""

    fleet: str
    subject: str
    robot: str | None = None

    @property
    def spec(self) -> KeySpec:
        """The table row of this key."""
        if self.subject.startswith("sim/truth"):
            return SIM_SUBJECTS["truth"]
        if self.subject == "sim/events":
            return SIM_SUBJECTS["events"]
        if self.subject == "sim/control":
            return SIM_SUBJECTS["control"]
        if self.robot is not None:
            return ROBOT_SUBJECTS[self.subject]
        return FLEET_SUBJECTS[self.subject]


def parse_key(key: str) -> ParsedKey:
    """Take a concrete key apart; raise :class:`KeySpaceError` if it is not in the key space."""
    parts = key.split("/")
    if len(parts) < 4 or parts[0] != PREFIX or parts[1] != VERSION_CHUNK:
        raise KeySpaceError(f"{key!r} is not under {ROOT}/")
    fleet = validate_id(parts[2], what="fleet id")
    rest = parts[3:]
    joined = "/".join(rest)
    if joined in FLEET_SUBJECTS:
        return ParsedKey(fleet=fleet, subject=joined)
    if rest[0] == "sim":
        if len(rest) == 3 and rest[1] == "truth":
            return ParsedKey(fleet, "sim/truth", validate_id(rest[2], what="robot id"))
        if len(rest) == 2 and rest[1] in ("events", "control"):
            return ParsedKey(fleet, f"sim/{rest[1]}")
        raise KeySpaceError(f"{key!r}: unknown simulation key")
    if len(rest) == 2 and rest[1] in ROBOT_SUBJECTS:
        return ParsedKey(fleet, rest[1], validate_id(rest[0], what="robot id"))
    raise KeySpaceError(f"{key!r}: unknown subject {joined!r}")


def robot_of(key: str) -> str | None:
    """The robot a robot key (or a ``sim/truth/<robot>`` key) is about; ``None`` for a fleet
    key (``world/alive``, ``offboard/alive``, ...) or a key outside the key space.

    Never raises: it runs in presence callbacks, which see every token under a wildcard.
    """
    try:
        return parse_key(key).robot
    except KeySpaceError:
        return None


def sim_truth_wildcard(fleet: str) -> str:
    """A key expression matching the ground truth of every simulated robot of the fleet."""
    validate_id(fleet, what="fleet id")
    return _checked(f"{ROOT}/{fleet}/sim/truth/*")


def owner_of(key: str) -> str | None:
    """The robot that alone publishes on ``key`` (a robot key of :data:`OWN_SUBJECTS`), or
    None: a fleet key, a key addressed to a robot, or a key outside the key space."""
    try:
        parsed = parse_key(key)
    except KeySpaceError:
        return None
    if parsed.robot is None or parsed.subject not in OWN_SUBJECTS:
        return None
    return parsed.robot


def qos_for(key: str) -> QoS:
    """The QoS the spec assigns to a concrete key."""
    return parse_key(key).spec.qos
