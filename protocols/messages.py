"""Every message the fleet exchanges, as pydantic v2 models.

Conventions (see ``protocols/README.md``):

- Units are in field names: ``_m``, ``_rad``, ``_mps``, ``_radps``, ``_s``, ``_ms``, ``_ns``.
- Poses are in the ``map`` frame unless a ``frame`` field says otherwise; yaw is
  counter-clockwise from +x, in radians, wrapped to (-pi, pi].
- Every payload starts with the same header: ``schema_version`` (the payload's schema; a
  receiver rejects versions it does not know), ``stamp_ns`` (integer nanoseconds of the
  *sender's* clock, ``time.time_ns()``; clocks of different robots are not assumed to agree),
  ``seq`` (per publisher, wraps at 2**32), ``sender`` (node id of the publisher) and
  ``session`` (the publisher's boot); the bus stamps ``seq`` and ``session``.
- Models are immutable (``frozen``) and reject unknown fields, so a typo on the wire is an
  error rather than a silently dropped value.
- Every number has a physical range (the ``*_LIMIT*`` constants below): positions within
  ±10 km, speeds within twice the fastest configurable robot, angles within ±2π, durations,
  counts and stamps within fixed bounds. A value outside is rejected like a malformed payload
  (``DecodeError`` reason ``range:<field>``), so that no number that passes can overflow the
  arithmetic of the control core. Stamps are checked against the receiver's clock only where a
  robot acts on them (``docs/safety.md``, bounded inputs): recordings keep their old stamps.

Size: Every model is here on purpose: the wire spec test (tests/protocols/test_protocol_spec.py) and the
codecs read the whole set from this one module.
"""

from __future__ import annotations

import math
import time
from enum import StrEnum
from typing import Annotated, ClassVar, Final, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from protocols.geometry import wrap_angle as wrap_angle  # re-exported for older imports

SCHEMA_VERSION: Final = 1
"""The schema version every payload of this release carries."""

_U32 = 2**32

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]

POSITION_LIMIT_M: Final = 10_000.0
"""A position lies within ±10 km of its frame's origin."""
SPEED_LIMIT_MPS: Final = 2.0
"""Twice the fastest forward speed a robot may be configured with (``max_v_mps`` ≤ 1)."""
YAW_RATE_LIMIT_RADPS: Final = 12.0
"""Twice the fastest yaw rate a robot may be configured with (``max_omega_radps`` ≤ 6)."""
ANGLE_LIMIT_RAD: Final = 2.0 * math.pi
"""Angles are wrapped to (-pi, pi] by their senders; one turn of slack either way."""
DURATION_LIMIT_S: Final = 1e9
"""Ages, clocks and periods in seconds (about 31 years)."""
DISTANCE_LIMIT_M: Final = 1e8
"""Cumulative distances (a wheel's odometry) in metres."""
COVARIANCE_LIMIT: Final = 1e12
"""Magnitude of a covariance entry (m², m·rad, rad²)."""
COUNT_LIMIT: Final = 2**63
"""Counters, versions and nanosecond stamps fit a signed 64-bit integer."""

Position = Annotated[float, Field(allow_inf_nan=False, ge=-POSITION_LIMIT_M,
                                  le=POSITION_LIMIT_M)]
Gap = Annotated[float, Field(allow_inf_nan=False, ge=-3 * POSITION_LIMIT_M,
                             le=3 * POSITION_LIMIT_M)]
"""A distance between two positions (m)."""
Speed = Annotated[float, Field(allow_inf_nan=False, ge=-SPEED_LIMIT_MPS, le=SPEED_LIMIT_MPS)]
YawRate = Annotated[float, Field(allow_inf_nan=False, ge=-YAW_RATE_LIMIT_RADPS,
                                 le=YAW_RATE_LIMIT_RADPS)]
Angle = Annotated[float, Field(allow_inf_nan=False, ge=-ANGLE_LIMIT_RAD, le=ANGLE_LIMIT_RAD)]
Duration = Annotated[float, Field(allow_inf_nan=False, ge=-DURATION_LIMIT_S,
                                  le=DURATION_LIMIT_S)]
Range = Annotated[float, Field(allow_inf_nan=False, ge=0.0, le=1000.0)]
"""A laser range or range limit (m)."""
Count = Annotated[int, Field(ge=0, lt=COUNT_LIMIT)]
NodeId = Annotated[str, Field(max_length=64, pattern=r"^[\x20-\x7e]*$")]
"""Printable ASCII, at most 64 characters (ids are validated further by the key space)."""


def now_ns() -> int:
    """Wall-clock time in integer nanoseconds, the clock ``stamp_ns`` uses."""
    return time.time_ns()


class Message(BaseModel):
    """Base of every payload: the common header.

    Subclasses set ``KIND`` (a short stable name used in the spec and in recordings) and
    ``ENCODING`` (``"json"`` or ``"binary"``; see :mod:`protocols.codec`).
    """

    model_config = ConfigDict(frozen=True, extra="forbid", ser_json_inf_nan="null")

    KIND: ClassVar[str] = "message"
    ENCODING: ClassVar[Literal["json", "binary"]] = "json"

    schema_version: Literal[1] = SCHEMA_VERSION
    stamp_ns: int = Field(default_factory=now_ns, ge=0, lt=COUNT_LIMIT)
    seq: int = Field(default=0, ge=0, lt=_U32)
    sender: NodeId = ""
    session: int = Field(default=0, ge=0, lt=2**64)
    """The publisher's boot: its wall clock (ns) when its bus opened; 0 = not stamped. The bus
    fills it and ``seq`` on publishing; receivers order samples by (``session``, ``seq``)."""


# --------------------------------------------------------------------------------------------
# Geometry
# --------------------------------------------------------------------------------------------


class Pose2D(BaseModel):
    """A planar pose."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    x_m: Position = 0.0
    y_m: Position = 0.0
    yaw_rad: Angle = 0.0


class Twist2D(BaseModel):
    """Body-frame velocity of a unicycle: forward speed and yaw rate."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    v_mps: Speed = 0.0
    omega_radps: YawRate = 0.0


def _identity_cov() -> tuple[float, ...]:
    return (1e-4, 0.0, 0.0, 0.0, 1e-4, 0.0, 0.0, 0.0, 1e-4)


Covariance3 = Annotated[
    tuple[Annotated[float, Field(allow_inf_nan=False, ge=-COVARIANCE_LIMIT,
                                 le=COVARIANCE_LIMIT)], ...],
    Field(min_length=9, max_length=9)]


# --------------------------------------------------------------------------------------------
# Per-robot streams
# --------------------------------------------------------------------------------------------


class PathReference(BaseModel):
    """A point of the column's path: where a follower's control law steered it to at the
    message's stamp, with that point's speed and yaw rate along the path."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    pose: Pose2D
    twist: Twist2D = Twist2D()


class PoseEstimate(Message):
    """A robot's estimate of its own pose and velocity, with uncertainty.

    ``covariance`` is the 3x3 covariance of (x_m, y_m, yaw_rad), row-major, in m² / rad².
    ``reference`` (followers only, while their law runs) is the point of the path the robot
    steered to at ``stamp_ns``: the robot behind tracks these points, the leader's path handed
    down the column, instead of this robot's own deviations from it (``docs/architecture.md``).
    """

    KIND: ClassVar[str] = "pose"

    pose: Pose2D
    twist: Twist2D = Twist2D()
    covariance: Covariance3 = Field(default_factory=_identity_cov)
    frame: Literal["map", "odom"] = "map"
    reference: PathReference | None = None


class Odometry(Message):
    """Wheel odometry integrated on the robot, in its ``odom`` frame.

    ``left_m`` / ``right_m`` are the cumulative distances rolled by each wheel since the agent
    started; they never jump across a board reset.
    """

    KIND: ClassVar[str] = "odom"

    pose: Pose2D
    twist: Twist2D = Twist2D()
    left_m: float = Field(default=0.0, allow_inf_nan=False, ge=-DISTANCE_LIMIT_M,
                          le=DISTANCE_LIMIT_M)
    right_m: float = Field(default=0.0, allow_inf_nan=False, ge=-DISTANCE_LIMIT_M,
                           le=DISTANCE_LIMIT_M)


class LaserScan(Message):
    """One sweep of a planar laser scanner, beams evenly spaced counter-clockwise.

    ``ranges_m[i]`` is the range of the beam at ``angle_min_rad + i * angle_increment_rad`` in
    the scanner frame; ``0.0`` means *no return* (error reading, nothing within range). On the
    wire it is the compact binary form documented in :mod:`protocols.codec` (millimetres).
    ``odom_pose`` is the robot's odometry pose at the scan's time, which lets the mapper seed
    its registration with wheel odometry without joining two streams.
    """

    KIND: ClassVar[str] = "scan"
    ENCODING: ClassVar[Literal["json", "binary"]] = "binary"

    angle_min_rad: Angle
    angle_increment_rad: Angle
    range_min_m: Range = 0.02
    range_max_m: Range = 5.6
    scan_time_s: float = Field(default=0.1, allow_inf_nan=False, ge=0.0, le=10.0)
    ranges_m: tuple[Range, ...] = Field(max_length=4096)
    odom_pose: Pose2D = Pose2D()


MAX_IMAGE_BYTES = 512 * 1024
"""Largest compressed image a :class:`CameraFrame` carries (512 KiB)."""
JPEG_SOI = b"\xff\xd8"
"""Every JPEG stream starts with the start-of-image marker."""


class CameraFrame(Message):
    """One compressed camera image of a robot's on-board camera (the paper's ``raspicam_node``).

    ``data`` is a complete JPEG stream (starts with the SOI marker, at most
    :data:`MAX_IMAGE_BYTES`); ``width`` and ``height`` are the image's size in pixels as the
    camera delivered it. On the wire it is the compact binary form of :mod:`protocols.codec`
    (header, a 9-byte body, the JPEG bytes unchanged).
    """

    KIND: ClassVar[str] = "camera"
    ENCODING: ClassVar[Literal["json", "binary"]] = "binary"

    format: Literal["jpeg"] = "jpeg"
    width: int = Field(ge=1, le=8192)
    height: int = Field(ge=1, le=8192)
    data: bytes = Field(min_length=len(JPEG_SOI), max_length=MAX_IMAGE_BYTES)

    @field_validator("data")
    @classmethod
    def _jpeg(cls, data: bytes) -> bytes:
        if not data.startswith(JPEG_SOI):
            raise ValueError("data is not a JPEG stream (no start-of-image marker)")
        return data


class VelocityCommand(Message):
    """A velocity command to one robot, valid for ``ttl_ms`` after it is *received*.

    The expiry is relative to the receiver's clock on arrival, so clock offsets between
    robots never make a command live longer; ``ttl_ms`` is capped at 300 ms by the safety chain.
    """

    KIND: ClassVar[str] = "cmd"

    v_mps: Speed
    omega_radps: YawRate
    ttl_ms: int = Field(default=300, ge=1, le=1000)


class Path(Message):
    """A planned path (for the leader to track), in the map frame."""

    KIND: ClassVar[str] = "plan"

    poses: tuple[Pose2D, ...] = Field(default=(), max_length=20000)
    goal_name: str = Field(default="", max_length=64)


class Goal(BaseModel):
    """An operator goal: a named point the leader must pass within ``tolerance_m``."""

    model_config = ConfigDict(frozen=True, extra="forbid", defer_build=True)

    name: str = Field(min_length=1, max_length=64)
    x_m: Position
    y_m: Position
    tolerance_m: float = Field(default=0.2, allow_inf_nan=False, gt=0, le=1000.0)


class GoalList(Message):
    """The ordered goals the leader must pass; a new list replaces the old one."""

    model_config = ConfigDict(defer_build=True)

    KIND: ClassVar[str] = "goals"

    goals: tuple[Goal, ...] = Field(default=(), max_length=256)


class GoalState(StrEnum):
    """Progress of one goal, as reported by the planner."""

    ACTIVE = "active"
    REACHED = "reached"
    UNREACHABLE = "unreachable"
    CANCELLED = "cancelled"


class GoalStatus(Message):
    """The planner's report on a goal: reached, or unreachable with the reason."""

    model_config = ConfigDict(defer_build=True)

    KIND: ClassVar[str] = "goal_status"

    goal_name: str = Field(max_length=64)
    state: GoalState
    reason: str = Field(default="", max_length=256)


class MapSaveReply(Message):
    """The offboard service's answer to an ``offboard/map_save`` query: the kept map written,
    or why not."""

    model_config = ConfigDict(defer_build=True)

    KIND: ClassVar[str] = "map_save"

    ok: bool
    folder: str = Field(default="", max_length=4096)
    """The folder written (``ok``), else the one asked for (may be empty)."""
    reason: str = Field(default="", max_length=256)
    """Why the map was not written; empty when ``ok``."""


class MapCorrection(Message):
    """The mapper's map→odom transform for one robot: ``map_pose = correction ∘ odom_pose``."""

    KIND: ClassVar[str] = "correction"

    map_from_odom: Pose2D
    odom_stamp_ns: Count = 0


class RobotState(StrEnum):
    """The safety state machine of a robot (documented in the README, "Safety and security")."""

    BOOT = "BOOT"
    READY = "READY"
    RUNNING = "RUNNING"
    DEGRADED = "DEGRADED"
    HOLD = "HOLD"
    ESTOP = "ESTOP"
    FAULT = "FAULT"


class Role(StrEnum):
    """What a node does in the fleet."""

    LEADER = "leader"
    FOLLOWER = "follower"


class RobotStatus(Message):
    """A robot's health: state machine state, faults, link ages and rejection counters.

    ``link_ages_s`` maps a link name (``"predecessor"``, ``"arduino"``, ``"scan"``, ``"plan"``,
    ``"router"``) to the age in seconds of the last valid data on it. ``rejected`` counts
    rejected inputs by source and reason (``"serial:crc"``, ``"bus:pose:malformed"``, ...).
    ``recoveries`` counts the short stalls of the agent's loop and lone trips of its board's
    watchdog that went on by themselves since the agent started (safety rules 3a and 6a).
    ``course_s`` is a course leader's course clock (s; negative during the start delay, None
    for any other robot or before the course is started): it stands while the leader is held
    or blocked, so it says how far through its course the leader is.
    """

    KIND: ClassVar[str] = "status"

    robot_id: NodeId
    role: Role
    state: RobotState
    index: int = Field(default=-1, ge=-1, le=256)
    predecessor: NodeId | None = None
    convoy_id: str = Field(default="", max_length=64)
    topology_version: Count = 0
    faults: tuple[str, ...] = Field(default=(), max_length=64)
    link_ages_s: dict[str, Duration] = Field(default_factory=dict, max_length=32)
    rejected: dict[str, Count] = Field(default_factory=dict, max_length=128)
    pose: Pose2D = Pose2D()
    v_mps: Speed = 0.0
    gap_m: Gap | None = None
    controller: str = Field(default="", max_length=32)
    recoveries: Count = 0
    course_s: Duration | None = None


class Column(BaseModel):
    """One convoy: an ordered list of robot ids, index 0 leads."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    convoy_id: str = Field(default="main", min_length=1, max_length=64)
    robots: tuple[NodeId, ...] = Field(default=(), max_length=256)

    @field_validator("robots")
    @classmethod
    def _unique(cls, robots: tuple[str, ...]) -> tuple[str, ...]:
        if len(set(robots)) != len(robots):
            raise ValueError("a robot appears twice in one column")
        return robots


class TopologyMode(StrEnum):
    """A robot's state in the topology manager's state machine (``docs/topology.md``).

    A robot with no explicit mode in a topology is LEADING at index 0 and FOLLOWING elsewhere.
    """

    JOINING = "JOINING"
    """In its column, driving onto its predecessor's path; robots behind skip it."""
    FOLLOWING = "FOLLOWING"
    LEAVING = "LEAVING"
    """Still listed, pulling out (or stopping); robots behind skip it."""
    LEADING = "LEADING"
    HOLD = "HOLD"
    """Liveliness lost: the robots behind it hold until the operator confirms the re-targeting."""


SKIPPED_MODES = frozenset({TopologyMode.JOINING, TopologyMode.LEAVING})
"""Robots in these modes are skipped when the robot behind looks for its predecessor."""


class ConvoyTopology(Message):
    """Who follows whom: one or more columns, with a monotonically increasing ``version``.

    Robots act only on a version newer than the one they hold, so a late or repeated message
    never reorders the column. ``modes`` holds each robot's manager state when it is not the
    default one (LEADING at index 0, FOLLOWING elsewhere); ``pull_out_m`` the lateral offset
    (m, + = left of the path) a LEAVING robot pulls out to (0: it stops in its lane).
    """

    KIND: ClassVar[str] = "topology"

    version: Count
    columns: tuple[Column, ...] = Field(default=(), max_length=64)
    modes: dict[NodeId, TopologyMode] = Field(default_factory=dict, max_length=256)
    pull_out_m: dict[NodeId, Annotated[float, Field(allow_inf_nan=False, ge=-100.0, le=100.0)]
                     ] = Field(default_factory=dict, max_length=256)

    @field_validator("columns")
    @classmethod
    def _disjoint(cls, columns: tuple[Column, ...]) -> tuple[Column, ...]:
        seen: set[str] = set()
        for column in columns:
            for robot in column.robots:
                if robot in seen:
                    raise ValueError(f"robot {robot!r} is in two columns")
                seen.add(robot)
        return columns

    def locate(self, robot_id: str) -> tuple[Column, int] | None:
        """The column holding ``robot_id`` and its index in it, or ``None`` if absent."""
        for column in self.columns:
            if robot_id in column.robots:
                return column, column.robots.index(robot_id)
        return None

    def mode_of(self, robot_id: str) -> TopologyMode | None:
        """The robot's manager state (None when it is in no column)."""
        found = self.locate(robot_id)
        if found is None:
            return None
        explicit = self.modes.get(robot_id)
        if explicit is not None:
            return explicit
        return TopologyMode.LEADING if self.predecessor_of(robot_id) is None else (
            TopologyMode.FOLLOWING)

    def target_of(self, robot_id: str) -> tuple[str | None, int]:
        """The robot ``robot_id`` tracks and how many JOINING robots it skips to reach it.

        Robots ahead that are JOINING or LEAVING are skipped: a robot pulling out or still
        driving onto the path is never anyone's predecessor. A robot skipping ``k`` joining
        robots keeps ``k + 1`` time gaps to its target, which opens the joiners' places.
        """
        found = self.locate(robot_id)
        if found is None:
            return None, 0
        column, index = found
        skipped_joining = 0
        for ahead in reversed(column.robots[:index]):
            mode = self.modes.get(ahead)
            if mode in SKIPPED_MODES:
                skipped_joining += mode is TopologyMode.JOINING
                continue
            return ahead, skipped_joining
        return None, 0

    def predecessor_of(self, robot_id: str) -> str | None:
        """The robot ``robot_id`` follows, or ``None`` if it leads or is not in the topology."""
        return self.target_of(robot_id)[0]


class OccupancyGrid(Message):
    """A 2D occupancy grid in the map frame, row-major from the origin cell.

    ``cells`` holds one signed byte per cell: ``-1`` unknown, ``0..100`` occupancy probability
    in percent. ``origin_*`` is the map-frame position of cell (0, 0)'s corner. On the wire it
    is the compact binary form of :mod:`protocols.codec` (zlib-compressed cells).
    """

    model_config = ConfigDict(defer_build=True)

    KIND: ClassVar[str] = "map"
    ENCODING: ClassVar[Literal["json", "binary"]] = "binary"

    resolution_m: Annotated[float, Field(allow_inf_nan=False, ge=1e-3, le=100.0)]
    width: int = Field(ge=0, le=8192)
    height: int = Field(ge=0, le=8192)
    origin_x_m: Position = 0.0
    origin_y_m: Position = 0.0
    cells: bytes

    def model_post_init(self, __context: object) -> None:
        if len(self.cells) != self.width * self.height:
            raise ValueError(
                f"cells has {len(self.cells)} bytes, expected width*height = "
                f"{self.width * self.height}"
            )


class OperatorAction(StrEnum):
    """What an operator asks of the fleet."""

    ESTOP = "estop"
    RESUME = "resume"
    HOLD = "hold"
    RESUME_INPUTS = "resume_inputs"
    """The topology authority's resume after a change: clears only a HOLD that an input gone
    stale latched (rule 6/7a), never an operator's HOLD or ESTOP, whatever arrived first."""
    POSE = "pose"
    """Tell a standing robot where it is (``convoy pose``): ``pose``, or its configured
    initial pose when ``pose`` is None."""


class OperatorCommand(Message):
    """An operator's command: emergency stop, hold, resume (clear a latched HOLD/ESTOP), or
    set a robot's pose.

    ``targets`` empty means every robot of the fleet (a ``pose`` order needs exactly one).
    ``pose`` is the map-frame pose of a ``pose`` order.
    """

    KIND: ClassVar[str] = "operator"

    action: OperatorAction
    targets: tuple[NodeId, ...] = Field(default=(), max_length=256)
    reason: str = Field(default="", max_length=256)
    pose: Pose2D | None = None

    def applies_to(self, robot_id: str) -> bool:
        """Whether this command addresses ``robot_id``."""
        return not self.targets or robot_id in self.targets


class TopologyOp(StrEnum):
    """An operation on the convoy topology (``convoy join / leave / split / merge``)."""

    JOIN = "join"
    LEAVE = "leave"
    SPLIT = "split"
    MERGE = "merge"
    CONFIRM = "confirm"
    """The operator confirms the proposed re-targeting around a lost robot."""
    SETTLED = "settled"
    """A robot reports that its JOINING or LEAVING manoeuvre is done."""


class TopologyRequest(Message):
    """A request to the fleet's topology authority (from the CLI, a robot or any bus node).

    ``robot`` is the robot operated on (join, leave, split, confirm, settled); ``after`` the
    robot a joiner goes behind (None: the tail of ``convoy`` or of the first column);
    ``clear`` makes a leaver pull out of the lane instead of stopping in it; ``convoy`` and
    ``behind`` are the convoy ids of a merge (``convoy`` goes behind ``behind``);
    ``version`` is the topology version a SETTLED report refers to.
    """

    KIND: ClassVar[str] = "topology_request"

    op: TopologyOp
    robot: NodeId = ""
    after: NodeId | None = None
    clear: bool = False
    convoy: str = Field(default="", max_length=64)
    behind: str = Field(default="", max_length=64)
    version: Count = 0


class GroundTruth(Message):
    """Simulation only: a robot's true pose and velocity, published by the world simulator."""

    model_config = ConfigDict(defer_build=True)

    KIND: ClassVar[str] = "truth"

    robot_id: NodeId
    pose: Pose2D
    twist: Twist2D = Twist2D()
    sim_time_s: float = Field(default=0.0, allow_inf_nan=False, ge=0.0, le=DURATION_LIMIT_S)


class SimEventKind(StrEnum):
    """What the world simulator reports."""

    COLLISION_ROBOT = "collision_robot"
    COLLISION_WALL = "collision_wall"
    STARTED = "started"
    BOARD_FAULT = "board_fault"
    """A firmware board's simulator fell behind real time (or died): the board was cut off."""


class SimEvent(Message):
    """Simulation only: a collision (robot–robot or robot–wall) or a lifecycle event."""

    model_config = ConfigDict(defer_build=True)

    KIND: ClassVar[str] = "sim_event"

    kind: SimEventKind
    robots: tuple[NodeId, ...] = Field(default=(), max_length=8)
    x_m: Position = 0.0
    y_m: Position = 0.0
    sim_time_s: float = Field(default=0.0, allow_inf_nan=False, ge=0.0, le=DURATION_LIMIT_S)


class SimAction(StrEnum):
    """Fault injection and control of the world simulator (simulation only)."""

    UNPLUG = "unplug"
    """Close the robot's virtual Arduino socket and refuse connections (device gone)."""
    REPLUG = "replug"
    """Accept connections again (device back; it boots with a new HELLO)."""
    RESET_BOARD = "reset_board"
    """Reset the robot's virtual Arduino mid-run (new HELLO, motors disarmed)."""
    UNPLUG_LIDAR = "unplug_lidar"
    REPLUG_LIDAR = "replug_lidar"


class SimControl(Message):
    """Simulation only: an order to the world simulator, e.g. unplug a robot's Arduino."""

    model_config = ConfigDict(defer_build=True)

    KIND: ClassVar[str] = "sim_control"

    action: SimAction
    robot_id: NodeId


MESSAGE_TYPES: tuple[type[Message], ...] = (
    PoseEstimate,
    Odometry,
    LaserScan,
    CameraFrame,
    VelocityCommand,
    Path,
    GoalList,
    GoalStatus,
    MapSaveReply,
    MapCorrection,
    RobotStatus,
    ConvoyTopology,
    TopologyRequest,
    OccupancyGrid,
    OperatorCommand,
    GroundTruth,
    SimEvent,
    SimControl,
)
"""Every payload type, for codecs, fuzzing and recording."""

MESSAGE_BY_KIND: dict[str, type[Message]] = {m.KIND: m for m in MESSAGE_TYPES}


