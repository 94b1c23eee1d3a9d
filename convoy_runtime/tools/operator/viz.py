"""``convoy viz``: the convoy in Foxglove, live over its WebSocket protocol (and into MCAP).

Channels (frame ``map``; open Foxglove, *Open connection → Foxglove WebSocket*
``ws://127.0.0.1:8765``, and add a 3D panel):

=====================  ===========================  ==============================================
topic                  schema                       content
=====================  ===========================  ==============================================
``/convoy/robots``     ``foxglove.SceneUpdate``     each robot: body (cube), heading arrow, label
                                                    (id, state), and its trail (last ``trail_s``)
``/convoy/gaps``       ``foxglove.SceneUpdate``     a line from each robot to the one ahead, with
                                                    the body-to-body gap in metres
``/convoy/plan``       ``foxglove.SceneUpdate``     the planner's path and the operator goals
                                                    (yellow active, green reached, red
                                                    unreachable)
``/convoy/scan``       ``foxglove.LaserScan``       the leader's latest scan at its map pose
``/convoy/map``        ``foxglove.Grid``            the occupancy grid, RGBA (unknown grey and
                                                    translucent, free white, occupied black)
``/convoy/camera/R``   ``foxglove.CompressedImage`` robot R's camera frames (JPEG, unchanged),
                                                    frame ``camera/R``; one channel per robot,
                                                    advertised when its first frame arrives
=====================  ===========================  ==============================================

:class:`VizBridge` subscribes to the fleet on any bus and logs into a ``foxglove.Context``;
callbacks only store the latest values, a render thread publishes at ``rate_hz`` (the grid,
the plan and the goals again every :data:`REPUBLISH_S` so a viewer that connects late sees
them). Laptop side: needs the ``viz`` extra (foxglove-sdk) and numpy.
"""

from __future__ import annotations

import collections
import itertools
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from convoy_runtime.engine.bus import Bus, Received, Subscription
from convoy_runtime.engine.errors import ConvoyError
from protocols.keys import fleet_key, parse_key, robot_wildcard
from protocols.messages import (
    CameraFrame,
    ConvoyTopology,
    GoalList,
    GoalState,
    GoalStatus,
    LaserScan,
    OccupancyGrid,
    Pose2D,
    PoseEstimate,
    RobotStatus,
    Role,
)
from protocols.messages import Path as PlannedPath

FRAME = "map"
"""Every entity is in the map frame."""
REPUBLISH_S = 1.0
"""Slow-changing channels (grid, plan, goals) are sent again this often for late viewers."""
TOPICS = ("/convoy/robots", "/convoy/gaps", "/convoy/plan", "/convoy/scan", "/convoy/map")
"""The channels :class:`VizBridge` advertises at start."""
CAMERA_TOPIC_PREFIX = "/convoy/camera/"
"""Each robot's camera channel is this prefix + its id, added when its first frame arrives."""


def camera_topic(robot_id: str) -> str:
    """The Foxglove topic of ``robot_id``'s camera, e.g. ``/convoy/camera/r3``."""
    return CAMERA_TOPIC_PREFIX + robot_id


_PALETTE = ((0.85, 0.1, 0.1), (0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17),
            (0.58, 0.4, 0.74), (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5),
            (0.74, 0.74, 0.13), (0.09, 0.75, 0.81))
_GOAL_COLOURS = {GoalState.ACTIVE: (1.0, 0.8, 0.0), GoalState.REACHED: (0.1, 0.8, 0.2),
                 GoalState.UNREACHABLE: (0.9, 0.1, 0.1), GoalState.CANCELLED: (0.5, 0.5, 0.5)}


class VizError(ConvoyError):
    """The viewer cannot start: foxglove-sdk missing, port taken, or MCAP file not writable."""


def _require_foxglove() -> Any:
    try:
        import foxglove
    except ImportError:
        raise VizError("convoy viz needs foxglove-sdk: pip install 'convoy-runtime[viz]'"
                       ) from None
    return foxglove


@dataclass
class _State:
    lock: threading.Lock = field(default_factory=threading.Lock)
    poses: dict[str, PoseEstimate] = field(default_factory=dict)
    trails: dict[str, collections.deque[tuple[float, float]]] = field(default_factory=dict)
    status: dict[str, RobotStatus] = field(default_factory=dict)
    topology: ConvoyTopology | None = None
    scan: tuple[str, LaserScan] | None = None
    scan_new: bool = False
    grid: OccupancyGrid | None = None
    grid_new: bool = False
    plan: PlannedPath | None = None
    goals: GoalList | None = None
    goal_states: dict[str, GoalState] = field(default_factory=dict)
    plan_new: bool = False
    camera: dict[str, CameraFrame] = field(default_factory=dict)
    """The newest frame of each robot not yet shown."""


class VizBridge:
    """Turns the fleet's traffic into Foxglove channels of ``context``.

    Args:
        bus: where the fleet is (``ZenohBus`` live, ``MemoryBus`` in tests).
        fleet: the fleet id.
        context: a ``foxglove.Context`` the server (and MCAP writer) are bound to.
        rate_hz: how often robots and gaps are published.
        trail_s: how much of each robot's path its trail shows.
    """

    def __init__(self, bus: Bus, fleet: str, *, context: Any, rate_hz: float = 10.0,
                 trail_s: float = 30.0, robot_radius_m: float = 0.08) -> None:
        _require_foxglove()
        from foxglove.channels import GridChannel, LaserScanChannel, SceneUpdateChannel

        self.fleet = fleet
        self.rate_hz = rate_hz
        self.robot_radius_m = robot_radius_m
        self._trail_len = max(2, int(trail_s * 20))
        self._bus = bus
        self._state = _State()
        self._robots = SceneUpdateChannel("/convoy/robots", context=context)
        self._gaps = SceneUpdateChannel("/convoy/gaps", context=context)
        self._plan = SceneUpdateChannel("/convoy/plan", context=context)
        self._scan = LaserScanChannel("/convoy/scan", context=context)
        self._map = GridChannel("/convoy/map", context=context)
        self._context = context
        self._cameras: dict[str, Any] = {}
        self.sent: dict[str, int] = dict.fromkeys(TOPICS, 0)
        self._subs: list[Subscription] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- lifecycle ---------------------------------------------------------------------------

    def start(self) -> None:
        """Subscribe to the fleet and start the render thread."""
        f, bus = self.fleet, self._bus
        self._subs = [
            bus.subscribe(robot_wildcard(f, "pose"), PoseEstimate, self._on_pose),
            bus.subscribe(robot_wildcard(f, "status"), RobotStatus, self._on_status),
            bus.subscribe(robot_wildcard(f, "scan"), LaserScan, self._on_scan),
            bus.subscribe(robot_wildcard(f, "camera"), CameraFrame, self._on_camera),
            bus.subscribe(fleet_key(f, "topology"), ConvoyTopology, self._on_topology),
            bus.subscribe(fleet_key(f, "map"), OccupancyGrid, self._on_map),
            bus.subscribe(fleet_key(f, "plan"), PlannedPath, self._on_plan),
            bus.subscribe(fleet_key(f, "goals"), GoalList, self._on_goals),
            bus.subscribe(fleet_key(f, "goal_status"), GoalStatus, self._on_goal_status),
        ]
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="viz-render", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Unsubscribe, stop the render thread and close the channels."""
        for sub in self._subs:
            sub.close()
        self._subs.clear()
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        for channel in (self._robots, self._gaps, self._plan, self._scan, self._map,
                        *self._cameras.values()):
            channel.close()
        self._cameras.clear()

    @property
    def robots_seen(self) -> int:
        """How many robots have published a pose."""
        with self._state.lock:
            return len(self._state.poses)

    # -- transport callbacks ---------------------------------------------------------------

    def _on_pose(self, rec: Received[PoseEstimate]) -> None:
        robot = parse_key(rec.key).robot
        if robot is None:
            return
        with self._state.lock:
            self._state.poses[robot] = rec.msg
            trail = self._state.trails.setdefault(robot, collections.deque(maxlen=self._trail_len))
            trail.append((rec.msg.pose.x_m, rec.msg.pose.y_m))

    def _on_status(self, rec: Received[RobotStatus]) -> None:
        with self._state.lock:
            self._state.status[rec.msg.robot_id] = rec.msg

    def _on_scan(self, rec: Received[LaserScan]) -> None:
        robot = parse_key(rec.key).robot or ""
        with self._state.lock:
            self._state.scan = (robot, rec.msg)
            self._state.scan_new = True

    def _on_camera(self, rec: Received[CameraFrame]) -> None:
        robot = parse_key(rec.key).robot
        if robot is None:
            return
        with self._state.lock:
            self._state.camera[robot] = rec.msg

    def _on_topology(self, rec: Received[ConvoyTopology]) -> None:
        with self._state.lock:
            if self._state.topology is None or rec.msg.version >= self._state.topology.version:
                self._state.topology = rec.msg

    def _on_map(self, rec: Received[OccupancyGrid]) -> None:
        with self._state.lock:
            self._state.grid = rec.msg
            self._state.grid_new = True

    def _on_plan(self, rec: Received[PlannedPath]) -> None:
        with self._state.lock:
            self._state.plan = rec.msg
            self._state.plan_new = True

    def _on_goals(self, rec: Received[GoalList]) -> None:
        with self._state.lock:
            self._state.goals = rec.msg
            self._state.goal_states = {}
            self._state.plan_new = True

    def _on_goal_status(self, rec: Received[GoalStatus]) -> None:
        with self._state.lock:
            self._state.goal_states[rec.msg.goal_name] = rec.msg.state
            self._state.plan_new = True

    # -- rendering -----------------------------------------------------------------------------

    def _run(self) -> None:
        period_s = 1.0 / self.rate_hz
        last_slow = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            slow = now - last_slow >= REPUBLISH_S
            if slow:
                last_slow = now
            self.render_once(force_slow=slow)
            self._stop.wait(period_s)

    def render_once(self, *, force_slow: bool = False) -> None:
        """Publish the robots and gaps, and whatever else is new (everything if
        ``force_slow``)."""
        with self._state.lock:
            poses = dict(self._state.poses)
            trails = {k: list(v) for k, v in self._state.trails.items()}
            status = dict(self._state.status)
            topo = self._state.topology
            scan = self._state.scan if self._state.scan_new else None
            grid = self._state.grid if (self._state.grid_new or force_slow) else None
            plan_due = self._state.plan_new or force_slow
            plan, goals, goal_states = self._state.plan, self._state.goals, dict(self._state.goal_states)
            self._state.scan_new = self._state.grid_new = self._state.plan_new = False
            frames, self._state.camera = self._state.camera, {}
        order = self._order(poses, status, topo)
        if poses:
            self._robots.log(self._robot_scene(poses, trails, status, order))
            self.sent["/convoy/robots"] += 1
            self._gaps.log(self._gap_scene(poses, status, order))
            self.sent["/convoy/gaps"] += 1
        if scan is not None:
            self._scan.log(self._laser(scan[0], scan[1], poses))
            self.sent["/convoy/scan"] += 1
        if grid is not None:
            self._map.log(grid_message(grid))
            self.sent["/convoy/map"] += 1
        if plan_due and (plan is not None or goals is not None):
            self._plan.log(self._plan_scene(plan, goals, goal_states))
            self.sent["/convoy/plan"] += 1
        for robot, frame in sorted(frames.items()):
            self._log_camera(robot, frame)

    def _log_camera(self, robot: str, frame: CameraFrame) -> None:
        from foxglove.channels import CompressedImageChannel
        from foxglove.messages import CompressedImage

        topic = camera_topic(robot)
        channel = self._cameras.get(robot)
        if channel is None:
            channel = CompressedImageChannel(topic, context=self._context)
            self._cameras[robot] = channel
        channel.log(CompressedImage(timestamp=_stamp(frame.stamp_ns), frame_id=f"camera/{robot}",
                                    data=frame.data, format=frame.format))
        self.sent[topic] = self.sent.get(topic, 0) + 1

    @staticmethod
    def _order(poses: dict[str, PoseEstimate], status: dict[str, RobotStatus],
               topo: ConvoyTopology | None) -> list[str]:
        if topo is not None and topo.columns:
            return [r for r in topo.columns[0].robots if r in poses]
        indexed = sorted((st.index, rid) for rid, st in status.items()
                         if st.index >= 0 and rid in poses)
        return [rid for _, rid in indexed]

    def _robot_scene(self, poses: dict[str, PoseEstimate], trails: dict[str, list[Any]],
                     status: dict[str, RobotStatus], order: list[str]) -> Any:
        from foxglove.messages import (
            ArrowPrimitive,
            CubePrimitive,
            LinePrimitive,
            LinePrimitiveLineType,
            SceneEntity,
            SceneUpdate,
            TextPrimitive,
            Vector3,
        )

        entities = []
        r = self.robot_radius_m
        for rid, msg in sorted(poses.items()):
            index = order.index(rid) if rid in order else len(_PALETTE) - 1
            colour = _PALETTE[index % len(_PALETTE)]
            st = status.get(rid)
            label = rid if st is None else f"{rid} {st.state.value}"
            if st is not None and st.role is Role.LEADER:
                label += " (leader)"
            body = _pose3(msg.pose, z_m=r * 0.5)
            entities.append(SceneEntity(
                timestamp=_stamp(msg.stamp_ns), frame_id=FRAME, id=f"robot/{rid}",
                cubes=[CubePrimitive(pose=body, size=Vector3(x=2 * r, y=1.5 * r, z=r),
                                     color=_colour(colour))],
                arrows=[ArrowPrimitive(pose=_pose3(msg.pose, z_m=r * 1.1), shaft_length=r,
                                       shaft_diameter=r * 0.2, head_length=r * 0.6,
                                       head_diameter=r * 0.5, color=_colour(colour))],
                texts=[TextPrimitive(pose=_pose3(msg.pose, z_m=r * 3), billboard=True,
                                     font_size=14.0, scale_invariant=True,
                                     color=_colour((1.0, 1.0, 1.0)), text=label)],
                lines=[LinePrimitive(type=LinePrimitiveLineType.LineStrip,
                                     pose=_pose3(Pose2D()), thickness=0.02,
                                     points=[_point(x, y, 0.01) for x, y in trails.get(rid, [])],
                                     color=_colour(colour, a=0.7))],
            ))
        return SceneUpdate(entities=entities)

    def _gap_scene(self, poses: dict[str, PoseEstimate], status: dict[str, RobotStatus],
                   order: list[str]) -> Any:
        from foxglove.messages import (
            LinePrimitive,
            LinePrimitiveLineType,
            SceneEntity,
            SceneUpdate,
            TextPrimitive,
        )

        entities = []
        for ahead, behind in itertools.pairwise(order):
            a, b = poses[ahead].pose, poses[behind].pose
            st = status.get(behind)
            gap_m = st.gap_m if st is not None and st.gap_m is not None else (
                math.hypot(a.x_m - b.x_m, a.y_m - b.y_m) - 2 * self.robot_radius_m)
            colour = (0.1, 0.8, 0.2) if gap_m >= 0.15 else (0.9, 0.1, 0.1)
            mid = Pose2D(x_m=(a.x_m + b.x_m) / 2, y_m=(a.y_m + b.y_m) / 2)
            entities.append(SceneEntity(
                timestamp=_stamp(poses[behind].stamp_ns), frame_id=FRAME,
                id=f"gap/{behind}",
                lines=[LinePrimitive(type=LinePrimitiveLineType.LineStrip, pose=_pose3(Pose2D()),
                                     thickness=0.015,
                                     points=[_point(b.x_m, b.y_m, 0.05),
                                             _point(a.x_m, a.y_m, 0.05)],
                                     color=_colour(colour))],
                texts=[TextPrimitive(pose=_pose3(mid, z_m=0.1), billboard=True, font_size=12.0,
                                     scale_invariant=True, color=_colour(colour),
                                     text=f"{gap_m:.2f} m")],
            ))
        return SceneUpdate(entities=entities)

    def _laser(self, robot: str, scan: LaserScan, poses: dict[str, PoseEstimate]) -> Any:
        from foxglove.messages import LaserScan as FoxScan

        at = poses[robot].pose if robot in poses else scan.odom_pose
        n = len(scan.ranges_m)
        ranges = [r if r > 0 else math.nan for r in scan.ranges_m]
        return FoxScan(timestamp=_stamp(scan.stamp_ns), frame_id=FRAME, pose=_pose3(at, z_m=0.1),
                       start_angle=scan.angle_min_rad,
                       end_angle=scan.angle_min_rad + scan.angle_increment_rad * max(0, n - 1),
                       ranges=ranges)

    def _plan_scene(self, plan: PlannedPath | None, goals: GoalList | None,
                    states: dict[str, GoalState]) -> Any:
        from foxglove.messages import (
            LinePrimitive,
            LinePrimitiveLineType,
            SceneEntity,
            SceneUpdate,
            SpherePrimitive,
            TextPrimitive,
            Vector3,
        )

        entities = []
        if plan is not None:
            entities.append(SceneEntity(
                timestamp=_stamp(plan.stamp_ns), frame_id=FRAME, id="plan",
                lines=[LinePrimitive(type=LinePrimitiveLineType.LineStrip, pose=_pose3(Pose2D()),
                                     thickness=0.03,
                                     points=[_point(p.x_m, p.y_m, 0.02) for p in plan.poses],
                                     color=_colour((0.2, 0.6, 1.0), a=0.9))],
            ))
        for goal in goals.goals if goals is not None else ():
            colour = _GOAL_COLOURS.get(states.get(goal.name, GoalState.ACTIVE), (1.0, 0.8, 0.0))
            at = Pose2D(x_m=goal.x_m, y_m=goal.y_m)
            d = 2 * goal.tolerance_m
            entities.append(SceneEntity(
                timestamp=_stamp(goals.stamp_ns if goals else 0), frame_id=FRAME,
                id=f"goal/{goal.name}",
                spheres=[SpherePrimitive(pose=_pose3(at, z_m=0.02),
                                         size=Vector3(x=d, y=d, z=0.02),
                                         color=_colour(colour, a=0.5))],
                texts=[TextPrimitive(pose=_pose3(at, z_m=0.2), billboard=True, font_size=16.0,
                                     scale_invariant=True, color=_colour(colour),
                                     text=goal.name)],
            ))
        return SceneUpdate(entities=entities)


def grid_message(grid: OccupancyGrid) -> Any:
    """A ``foxglove.Grid`` of ``grid``: RGBA cells, unknown grey and translucent."""
    import numpy as np
    from foxglove.messages import Grid, PackedElementField, PackedElementFieldNumericType, Vector2

    lut = np.zeros((256, 4), dtype=np.uint8)
    occupancy = np.clip(np.arange(256, dtype=np.int16), 0, 100)
    grey = (255 - occupancy * 255 // 100).astype(np.uint8)
    lut[:, 0] = lut[:, 1] = lut[:, 2] = grey
    lut[:, 3] = np.where(occupancy > 50, 255, 160).astype(np.uint8)
    lut[255] = (128, 128, 128, 60)  # -1 as an unsigned byte: unknown
    cells = np.frombuffer(grid.cells, dtype=np.uint8)
    rgba = lut[cells]
    u8 = PackedElementFieldNumericType.Uint8
    fields = [PackedElementField(name=name, offset=i, type=u8)
              for i, name in enumerate(("red", "green", "blue", "alpha"))]
    return Grid(timestamp=_stamp(grid.stamp_ns), frame_id=FRAME,
                pose=_pose3(Pose2D(x_m=grid.origin_x_m, y_m=grid.origin_y_m)),
                column_count=grid.width,
                cell_size=Vector2(x=grid.resolution_m, y=grid.resolution_m),
                row_stride=4 * grid.width, cell_stride=4, fields=fields, data=rgba.tobytes())


def _stamp(stamp_ns: int) -> Any:
    from foxglove.messages import Timestamp

    return Timestamp(sec=stamp_ns // 1_000_000_000, nsec=stamp_ns % 1_000_000_000)


def _colour(rgb: tuple[float, float, float], *, a: float = 1.0) -> Any:
    from foxglove.messages import Color

    return Color(r=rgb[0], g=rgb[1], b=rgb[2], a=a)


def _point(x_m: float, y_m: float, z_m: float = 0.0) -> Any:
    from foxglove.messages import Point3

    return Point3(x=x_m, y=y_m, z=z_m)


def _pose3(pose: Pose2D, *, z_m: float = 0.0) -> Any:
    from foxglove.messages import Pose, Quaternion, Vector3

    half = pose.yaw_rad / 2
    return Pose(position=Vector3(x=pose.x_m, y=pose.y_m, z=z_m),
                orientation=Quaternion(x=0.0, y=0.0, z=math.sin(half), w=math.cos(half)))


@dataclass
class VizServer:
    """A running viewer: the bridge, its WebSocket server and optional MCAP writer."""

    bridge: VizBridge
    server: Any
    writer: Any | None
    port: int
    context: Any
    """The ``foxglove.Context`` binding channels to sinks; it must live as long as they do."""

    def close(self) -> None:
        """Stop the bridge, then the server, then finish the MCAP file."""
        self.bridge.stop()
        self.server.stop()
        if self.writer is not None:
            self.writer.close()


def start_viz(bus: Bus, fleet: str, *, host: str = "127.0.0.1", port: int = 8765,
              mcap_path: Path | None = None, rate_hz: float = 10.0) -> VizServer:
    """Start a Foxglove WebSocket server on ``host:port`` fed by ``fleet`` on ``bus``.

    ``port`` 0 picks a free port (see :attr:`VizServer.port`). With ``mcap_path`` the same
    channels are also written to that MCAP file (overwritten if it exists).

    Raises:
        VizError: foxglove-sdk is missing, the port is taken, or the file cannot be written.
    """
    foxglove = _require_foxglove()
    context = foxglove.Context()
    try:
        server = foxglove.start_server(name=f"convoy {fleet}", host=host, port=port,
                                       context=context)
    except Exception as exc:  # the SDK raises its own error types from native code
        raise VizError(f"cannot serve Foxglove on {host}:{port}: {exc} (pass --port)") from None
    writer = None
    if mcap_path is not None:
        try:
            writer = foxglove.open_mcap(mcap_path, allow_overwrite=True, context=context)
        except Exception as exc:
            server.stop()
            raise VizError(f"cannot write {mcap_path}: {exc}") from None
    bridge = VizBridge(bus, fleet, context=context, rate_hz=rate_hz)
    bridge.start()
    return VizServer(bridge, server, writer, int(server.port), context)
