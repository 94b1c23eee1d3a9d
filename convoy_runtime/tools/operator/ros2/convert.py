"""Fleet payloads as ROS 2 messages: topics, frames, stamps.

One :class:`Ros2Converter` turns the fleet's payloads (key, bytes, receive time) into ROS 2
messages (instances of the ``rosbags`` type store's classes, ready for CDR):

=========================================  ======================================  ===========
ROS 2 topic                                type                                    from
=========================================  ======================================  ===========
``/tf``                                    ``tf2_msgs/msg/TFMessage``              odom, pose,
                                                                                   correction
``/<robot>/odom``                          ``nav_msgs/msg/Odometry``               odom
``/<robot>/pose``                          ``geometry_msgs/msg/PoseStamped``       pose
``/<robot>/scan``                          ``sensor_msgs/msg/LaserScan``           scan
``/<robot>/camera/image_raw/compressed``   ``sensor_msgs/msg/CompressedImage``     camera
``/<robot>/path``                          ``nav_msgs/msg/Path``                   pose
``/map``                                   ``nav_msgs/msg/OccupancyGrid``          map
``/plan``                                  ``nav_msgs/msg/Path``                   plan
``/diagnostics``                           ``diagnostic_msgs/msg/DiagnosticArray`` status
=========================================  ======================================  ===========

**Frames.** ``map`` → ``<robot>/odom`` → ``<robot>/base_link`` on ``/tf``; the scan is in
``<robot>/base_link``, the camera in ``<robot>/camera``. ``<robot>/odom`` → ``<robot>/base_link``
is the robot's wheel odometry at its stamp. ``map`` → ``<robot>/odom`` is the mapper's
correction when the robot has one, otherwise the transform that puts the odometry pose on the
robot's own map-frame pose estimate (``map_from_odom = pose ∘ odom⁻¹``), at the pose's stamp: so
``map`` → ``<robot>/base_link`` through the tree is exactly the robot's pose estimate.

**Stamps.** Every ``header.stamp`` is the sender's own ``stamp_ns``. Robots' clocks need not
agree (``convoy_runtime/engine/clock.py``), so by default (``stamps="mapped"``) each sender's stamps are
moved onto the receiving machine's clock by the offset :class:`~convoy_runtime.engine.clock.ClockMap`
estimates: the smallest ``receive − stamp`` seen from that sender. A robot's own timing (the
spacing of its stamps) is kept exactly; the stamps of different robots become comparable, which
tf lookups across robots need. ``stamps="robot"`` keeps the raw sender stamps.

**Paths.** ``/<robot>/path`` is the robot's own travelled path in the map frame: its pose
estimates, one point every :data:`PATH_STEP_M` of travel (the latest :data:`PATH_MAX_POINTS`),
published once a second of the robot's stamps.

**Values.** Lengths in metres, angles in radians, yaw as a quaternion about +z. A scan's
``0.0`` (no return) is ``+inf`` in ROS (REP-117: no return within range).
"""

from __future__ import annotations

import collections
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from convoy_runtime.engine.clock import ClockMap
from protocols.codec import decode
from protocols.errors import DecodeError, KeySpaceError
from protocols.geometry import compose, inverse
from protocols.keys import parse_key
from protocols.messages import (
    MESSAGE_BY_KIND,
    CameraFrame,
    LaserScan,
    MapCorrection,
    Message,
    OccupancyGrid,
    Odometry,
    Path,
    Pose2D,
    PoseEstimate,
    RobotState,
    RobotStatus,
)

MAP_FRAME = "map"

TF_TOPIC = "/tf"
MAP_TOPIC = "/map"
PLAN_TOPIC = "/plan"
DIAGNOSTICS_TOPIC = "/diagnostics"

TF_TYPE = "tf2_msgs/msg/TFMessage"
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
POSE_TYPE = "geometry_msgs/msg/PoseStamped"
SCAN_TYPE = "sensor_msgs/msg/LaserScan"
IMAGE_TYPE = "sensor_msgs/msg/CompressedImage"
GRID_TYPE = "nav_msgs/msg/OccupancyGrid"
PATH_TYPE = "nav_msgs/msg/Path"
DIAGNOSTICS_TYPE = "diagnostic_msgs/msg/DiagnosticArray"

ROS2_TYPES: tuple[str, ...] = (TF_TYPE, ODOMETRY_TYPE, POSE_TYPE, SCAN_TYPE, IMAGE_TYPE,
                               GRID_TYPE, PATH_TYPE, DIAGNOSTICS_TYPE)
"""Every ROS 2 type the converter writes."""

KINDS = frozenset({"pose", "odom", "scan", "camera", "map", "plan", "status", "correction"})
"""The payload kinds that become ROS 2 messages (the others have no ROS counterpart here)."""

PATH_STEP_M = 0.05
"""A robot's travelled path gets a point every this many metres."""
PATH_MAX_POINTS = 5000
"""At most this many (the latest) points in a robot's travelled path."""
PATH_PERIOD_NS = 1_000_000_000
"""A robot's travelled path is published once per this much of its stamps."""

DIAGNOSTIC_OK, DIAGNOSTIC_WARN, DIAGNOSTIC_ERROR = 0, 1, 2
STATE_LEVEL: dict[RobotState, int] = {
    RobotState.READY: DIAGNOSTIC_OK, RobotState.RUNNING: DIAGNOSTIC_OK,
    RobotState.BOOT: DIAGNOSTIC_WARN, RobotState.DEGRADED: DIAGNOSTIC_WARN,
    RobotState.HOLD: DIAGNOSTIC_WARN,
    RobotState.ESTOP: DIAGNOSTIC_ERROR, RobotState.FAULT: DIAGNOSTIC_ERROR,
}
"""Robot state → ``diagnostic_msgs/DiagnosticStatus`` level."""

Stamps = Literal["mapped", "robot"]


def clock_source(robot: str | None, kind: str) -> str:
    """Whose clock stamps a payload: the robot for its own keys, else the publishing service.

    A robot's ``correction`` is stamped by the offboard mapper, the fleet's ``map`` and
    ``plan`` by the mapper and the planner: each clock is mapped on its own.
    """
    if robot is None or kind == "correction":
        return kind
    return robot


def odom_frame(robot: str) -> str:
    """The odometry frame of ``robot``."""
    return f"{robot}/odom"


def base_frame(robot: str) -> str:
    """The body frame of ``robot`` (its scanner's frame too)."""
    return f"{robot}/base_link"


def camera_frame(robot: str) -> str:
    """The frame of ``robot``'s camera images."""
    return f"{robot}/camera"


def robot_topic(robot: str, name: str) -> str:
    """``/<robot>/<name>``."""
    return f"/{robot}/{name}"


def image_topic(robot: str) -> str:
    """The compressed-image topic of ``robot``'s camera (image_transport's naming)."""
    return robot_topic(robot, "camera/image_raw/compressed")


@dataclass(frozen=True, slots=True)
class RosMessage:
    """One ROS 2 message: where it goes, its type, the message, and its receive time."""

    topic: str
    msgtype: str
    msg: Any
    log_time_ns: int


def yaw_of(qz: float, qw: float) -> float:
    """The yaw of a rotation about +z given as a quaternion's z and w."""
    return 2.0 * math.atan2(qz, qw)


class Ros2Converter:
    """Turns fleet payloads into ROS 2 messages (not thread-safe: one caller at a time).

    Args:
        typestore: a ``rosbags`` type store (ROS 2 Humble or Jazzy) whose classes are used.
        stamps: ``"mapped"`` (each sender's stamps on this machine's clock) or ``"robot"``.
        offsets_ns: fixed per-source offsets (``receive − stamp``, ns) for ``"mapped"``, e.g.
            measured over a whole recording; sources not in it are estimated online.
        pose_tf_max_age_ns: a pose is put on ``/tf`` (map → odom) only when the robot's latest
            odometry is at most this much older or newer than the pose.
    """

    def __init__(self, typestore: Any, *, stamps: Stamps = "mapped",
                 offsets_ns: Mapping[str, int] | None = None,
                 pose_tf_max_age_ns: int = 200_000_000) -> None:
        if stamps not in ("mapped", "robot"):
            raise ValueError(f"stamps must be 'mapped' or 'robot', not {stamps!r}")
        self._types = typestore.types
        self._stamps = stamps
        self._offsets = dict(offsets_ns or {})
        self._clocks: dict[str, ClockMap] = {}
        self._odom: dict[str, Odometry] = {}
        self._corrected: set[str] = set()
        self._trails: dict[str, collections.deque[Any]] = {}
        self._trail_sent_ns: dict[str, int] = {}
        self._pose_tf_max_age_ns = pose_tf_max_age_ns
        self.skipped = 0
        """Payloads that could not be decoded (counted, never raised)."""

    # -- stamps ---------------------------------------------------------------------------

    def mapped_ns(self, source: str, stamp_ns: int, recv_ns: int) -> int:
        """``stamp_ns`` of ``source`` on the chosen time line."""
        if self._stamps == "robot":
            return stamp_ns
        fixed = self._offsets.get(source)
        if fixed is not None:
            return stamp_ns + fixed
        clock = self._clocks.get(source)
        if clock is None:
            clock = self._clocks[source] = ClockMap()
        clock.observe(stamp_ns, recv_ns)
        offset = clock.offset_ns
        return stamp_ns + (offset if offset is not None else 0)

    def _time(self, ns: int) -> Any:
        sec, nanosec = divmod(ns, 1_000_000_000)
        return self._types["builtin_interfaces/msg/Time"](sec=int(sec), nanosec=int(nanosec))

    def _header(self, ns: int, frame: str) -> Any:
        return self._types["std_msgs/msg/Header"](stamp=self._time(ns), frame_id=frame)

    # -- geometry ---------------------------------------------------------------------------

    def _pose3(self, pose: Pose2D) -> Any:
        t = self._types
        half = 0.5 * pose.yaw_rad
        return t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](x=pose.x_m, y=pose.y_m, z=0.0),
            orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(half),
                                                          w=math.cos(half)))

    def _transform(self, ns: int, parent: str, child: str, pose: Pose2D) -> Any:
        t = self._types
        half = 0.5 * pose.yaw_rad
        return t["geometry_msgs/msg/TransformStamped"](
            header=self._header(ns, parent), child_frame_id=child,
            transform=t["geometry_msgs/msg/Transform"](
                translation=t["geometry_msgs/msg/Vector3"](x=pose.x_m, y=pose.y_m, z=0.0),
                rotation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(half),
                                                           w=math.cos(half))))

    def _trail(self, robot: str, pose: Pose2D, ns: int, recv_ns: int) -> list[RosMessage]:
        trail = self._trails.get(robot)
        if trail is None:
            trail = self._trails[robot] = collections.deque(maxlen=PATH_MAX_POINTS)
        if not trail or math.hypot(pose.x_m - trail[-1][1].x_m,
                                   pose.y_m - trail[-1][1].y_m) >= PATH_STEP_M:
            trail.append((ns, pose))
        sent = self._trail_sent_ns.get(robot)
        if sent is not None and 0 <= ns - sent < PATH_PERIOD_NS:
            return []  # (a stamp before the last one: the robot restarted; send at once)
        self._trail_sent_ns[robot] = ns
        t = self._types
        poses = [t[POSE_TYPE](header=self._header(at, MAP_FRAME), pose=self._pose3(p))
                 for at, p in trail]
        path = t[PATH_TYPE](header=self._header(ns, MAP_FRAME), poses=poses)
        return [RosMessage(robot_topic(robot, "path"), PATH_TYPE, path, recv_ns)]

    def _tf(self, transforms: list[Any], recv_ns: int) -> RosMessage:
        return RosMessage(TF_TOPIC, TF_TYPE, self._types[TF_TYPE](transforms=transforms), recv_ns)

    # -- conversion -------------------------------------------------------------------------

    def convert(self, key: str, payload: bytes, recv_ns: int) -> list[RosMessage]:
        """The ROS 2 messages of one fleet payload (none for kinds without a counterpart)."""
        try:
            parsed = parse_key(key)
            kind = parsed.spec.payload
        except (KeySpaceError, KeyError):
            return []
        if kind not in KINDS:
            return []
        try:
            msg = decode(payload, MESSAGE_BY_KIND[kind])
        except DecodeError:
            self.skipped += 1
            return []
        return self.convert_message(msg, parsed.robot, recv_ns,
                                    source=clock_source(parsed.robot, kind))

    def convert_message(self, msg: Message, robot: str | None, recv_ns: int, *,
                        source: str) -> list[RosMessage]:
        """The ROS 2 messages of one decoded payload from ``robot`` (None: a fleet key)."""
        ns = self.mapped_ns(source, msg.stamp_ns, recv_ns)
        np = _numpy()
        t = self._types
        if robot is None:
            if isinstance(msg, OccupancyGrid):
                info = t["nav_msgs/msg/MapMetaData"](
                    map_load_time=self._time(ns), resolution=float(msg.resolution_m),
                    width=msg.width, height=msg.height,
                    origin=self._pose3(Pose2D(x_m=msg.origin_x_m, y_m=msg.origin_y_m)))
                grid = t[GRID_TYPE](header=self._header(ns, MAP_FRAME), info=info,
                                    data=np.frombuffer(msg.cells, dtype=np.int8).copy())
                return [RosMessage(MAP_TOPIC, GRID_TYPE, grid, recv_ns)]
            if isinstance(msg, Path):
                poses = [t[POSE_TYPE](header=self._header(ns, MAP_FRAME), pose=self._pose3(p))
                         for p in msg.poses]
                path = t[PATH_TYPE](header=self._header(ns, MAP_FRAME), poses=poses)
                return [RosMessage(PLAN_TOPIC, PATH_TYPE, path, recv_ns)]
            return []
        if isinstance(msg, Odometry):
            self._odom[robot] = msg
            twist = t["geometry_msgs/msg/Twist"](
                linear=t["geometry_msgs/msg/Vector3"](x=msg.twist.v_mps, y=0.0, z=0.0),
                angular=t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=msg.twist.omega_radps))
            odom = t[ODOMETRY_TYPE](
                header=self._header(ns, odom_frame(robot)), child_frame_id=base_frame(robot),
                pose=t["geometry_msgs/msg/PoseWithCovariance"](
                    pose=self._pose3(msg.pose), covariance=np.zeros(36, dtype=np.float64)),
                twist=t["geometry_msgs/msg/TwistWithCovariance"](
                    twist=twist, covariance=np.zeros(36, dtype=np.float64)))
            return [self._tf([self._transform(ns, odom_frame(robot), base_frame(robot),
                                              msg.pose)], recv_ns),
                    RosMessage(robot_topic(robot, "odom"), ODOMETRY_TYPE, odom, recv_ns)]
        if isinstance(msg, PoseEstimate):
            frame = MAP_FRAME if msg.frame == "map" else odom_frame(robot)
            out = [RosMessage(robot_topic(robot, "pose"), POSE_TYPE,
                              t[POSE_TYPE](header=self._header(ns, frame),
                                           pose=self._pose3(msg.pose)), recv_ns)]
            odom_msg = self._odom.get(robot)
            if (msg.frame == "map" and robot not in self._corrected and odom_msg is not None
                    and abs(odom_msg.stamp_ns - msg.stamp_ns) <= self._pose_tf_max_age_ns):
                p, o = msg.pose, odom_msg.pose
                x, y, yaw = compose((p.x_m, p.y_m, p.yaw_rad), inverse((o.x_m, o.y_m, o.yaw_rad)))
                map_from_odom = Pose2D(x_m=x, y_m=y, yaw_rad=yaw)
                out.insert(0, self._tf([self._transform(ns, MAP_FRAME, odom_frame(robot),
                                                        map_from_odom)], recv_ns))
            if msg.frame == "map":
                out.extend(self._trail(robot, msg.pose, ns, recv_ns))
            return out
        if isinstance(msg, MapCorrection):
            self._corrected.add(robot)
            return [self._tf([self._transform(ns, MAP_FRAME, odom_frame(robot),
                                              msg.map_from_odom)], recv_ns)]
        if isinstance(msg, LaserScan):
            n = len(msg.ranges_m)
            ranges = np.array(msg.ranges_m, dtype=np.float32)
            ranges[ranges == 0.0] = np.inf
            scan = t[SCAN_TYPE](
                header=self._header(ns, base_frame(robot)), angle_min=msg.angle_min_rad,
                angle_max=msg.angle_min_rad + max(n - 1, 0) * msg.angle_increment_rad,
                angle_increment=msg.angle_increment_rad, time_increment=0.0,
                scan_time=msg.scan_time_s, range_min=msg.range_min_m,
                range_max=msg.range_max_m, ranges=ranges,
                intensities=np.zeros(0, dtype=np.float32))
            return [RosMessage(robot_topic(robot, "scan"), SCAN_TYPE, scan, recv_ns)]
        if isinstance(msg, CameraFrame):
            image = t[IMAGE_TYPE](header=self._header(ns, camera_frame(robot)),
                                  format=msg.format,
                                  data=np.frombuffer(msg.data, dtype=np.uint8).copy())
            return [RosMessage(image_topic(robot), IMAGE_TYPE, image, recv_ns)]
        if isinstance(msg, RobotStatus):
            values = [t["diagnostic_msgs/msg/KeyValue"](key=k, value=v)
                      for k, v in status_values(msg)]
            status = t["diagnostic_msgs/msg/DiagnosticStatus"](
                level=STATE_LEVEL[msg.state], name=f"convoy/{msg.robot_id}",
                message=status_message(msg), hardware_id=msg.robot_id, values=values)
            array = t[DIAGNOSTICS_TYPE](header=self._header(ns, ""), status=[status])
            return [RosMessage(DIAGNOSTICS_TOPIC, DIAGNOSTICS_TYPE, array, recv_ns)]
        return []


def status_message(status: RobotStatus) -> str:
    """The one-line message of a robot's diagnostic status: its state, then its faults."""
    faults = ", ".join(status.faults)
    return f"{status.state.value}: {faults}" if faults else status.state.value


def _text(value: object) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)
    return str(value)


def status_values(status: RobotStatus) -> list[tuple[str, str]]:
    """The key/value pairs of a robot's diagnostic status, in a fixed order.

    Floats are written with ``repr`` (they read back exactly); ``None`` is the empty string.
    """
    pairs: list[tuple[str, object]] = [
        ("role", status.role.value), ("state", status.state.value), ("index", status.index),
        ("predecessor", status.predecessor), ("convoy_id", status.convoy_id),
        ("topology_version", status.topology_version), ("controller", status.controller),
        ("v_mps", status.v_mps), ("gap_m", status.gap_m), ("recoveries", status.recoveries),
        ("course_s", status.course_s), ("x_m", status.pose.x_m), ("y_m", status.pose.y_m),
        ("yaw_rad", status.pose.yaw_rad), ("faults", ",".join(status.faults)),
    ]
    pairs += [(f"link_age_s/{name}", age) for name, age in sorted(status.link_ages_s.items())]
    pairs += [(f"rejected/{name}", n) for name, n in sorted(status.rejected.items())]
    return [(k, _text(v)) for k, v in pairs]


def _numpy() -> Any:
    import numpy

    return numpy


def typestore_for(distro: str) -> Any:
    """The ``rosbags`` type store of a ROS 2 distribution (``"humble"`` or ``"jazzy"``).

    Raises:
        ValueError: another distribution.
        ImportError: ``rosbags`` is not installed (``pip install 'convoy-runtime[ros2]'``).
    """
    from rosbags.typesys import Stores, get_typestore

    stores = {"humble": Stores.ROS2_HUMBLE, "jazzy": Stores.ROS2_JAZZY}
    try:
        return get_typestore(stores[distro])
    except KeyError:
        raise ValueError(f"unknown ROS 2 distribution {distro!r}; known: "
                         f"{', '.join(sorted(stores))}") from None
