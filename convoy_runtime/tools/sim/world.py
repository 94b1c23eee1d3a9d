"""The world simulator's physics: differential-drive robots on a map.

Two layers, as everywhere in the engine:

- :class:`World`, here, is the pure physics core (no sockets, no threads, no clock): robots
  integrate their wheel speeds through a first-order motor lag with speed and acceleration
  limits, wheel slip and a per-side wheel radius bias; each wheel keeps a cumulative integer
  encoder count; robot–robot (disc–disc) and robot–wall (disc–segment, disc–circle) contacts are
  detected, a robot that would penetrate an obstacle is stopped against it, and each contact
  *episode* is reported once. ``World.step(dt_s)`` advances it.
- :class:`~convoy_runtime.tools.sim.world_runner.WorldRunner` is the shell: it owns a
  :class:`World`, serves the robots' virtual devices on TCP, runs the physics in real time and
  talks to the bus (:mod:`convoy_runtime.tools.sim.world_runner`).

Frames and units: map frame, metres, radians counter-clockwise from +x; a robot's pose is the
centre of its wheel axle, which is also the centre of its body disc.
"""

from __future__ import annotations

import logging
import math
import random
from dataclasses import dataclass

from convoy_runtime.engine.config import GeometrySettings
from convoy_runtime.engine.errors import ConfigError
from convoy_runtime.tools.sim.world_config import DynamicsSettings
from convoy_runtime.tools.sim.world_map import WorldMap, open_floor
from protocols.geometry import wrap_angle
from protocols.messages import (
    Pose2D,
    SimEventKind,
    Twist2D,
)

__all__ = [
    "Collision",
    "RobotParams",
    "World",
]

log = logging.getLogger(__name__)

_TWO_PI = 2.0 * math.pi

CONTACT_RELEASE_M = 0.005
"""A contact episode ends only once the bodies are this far apart (hysteresis): a robot that
jitters against a wall, or is stopped a fraction of a millimetre from it, stays in one episode."""

_CONTACT_BISECTIONS = 12
"""A move stopped by a wall ends within 2^-12 of it (a sub-step is at most 4 cm: 10 µm)."""

_MAX_SUBSTEP_FRACTION = 0.4
"""A sub-step moves a body at most this fraction of the smallest robot radius, so a contact is
always seen before a body could pass through a wall or another robot (no tunnelling)."""


# -- physics core ------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RobotParams:
    """Physical parameters of one simulated robot (SI units).

    ``wheel_radius_m`` is the *nominal* radius the robot's software believes in; the true
    radii are ``wheel_radius_m * (1 + radius_error_left/right)``.
    """

    wheel_radius_m: float = 0.033
    wheel_base_m: float = 0.16
    ticks_per_rev: int = 1440
    body_radius_m: float = 0.1
    motor_time_constant_s: float = 0.05
    max_wheel_speed_radps: float = 12.0
    max_wheel_accel_radps2: float = 40.0
    slip_sigma: float = 0.0
    slip_correlation_s: float = 0.1
    radius_error_left: float = 0.0
    radius_error_right: float = 0.0

    @classmethod
    def from_settings(cls, geometry: GeometrySettings, dynamics: DynamicsSettings) -> RobotParams:
        """Parameters from the config sections of a robot."""
        return cls(
            wheel_radius_m=geometry.wheel_radius_m,
            wheel_base_m=geometry.wheel_base_m,
            ticks_per_rev=geometry.ticks_per_rev,
            body_radius_m=geometry.radius_m,
            motor_time_constant_s=dynamics.motor_time_constant_s,
            max_wheel_speed_radps=dynamics.max_wheel_speed_radps,
            max_wheel_accel_radps2=dynamics.max_wheel_accel_radps2,
            slip_sigma=dynamics.slip_sigma,
            slip_correlation_s=dynamics.slip_correlation_s,
            radius_error_left=dynamics.radius_error_left,
            radius_error_right=dynamics.radius_error_right,
        )


@dataclass(frozen=True, slots=True)
class Collision:
    """The start of one contact episode: ``robots`` touched a wall (one id) or each other (two).

    ``x_m``, ``y_m`` is the contact point, ``sim_time_s`` the simulated time it began.
    """

    kind: SimEventKind
    robots: tuple[str, ...]
    x_m: float
    y_m: float
    sim_time_s: float


class _Robot:
    """Mutable state of one robot (slots, plain floats: the step loop is hot)."""

    __slots__ = (
        "angle_l", "angle_r", "blocked", "distance_m", "id", "omega", "params", "r_left",
        "r_right", "rng", "setpoint_l", "setpoint_r", "slip_l", "slip_r", "slip_until",
        "speed_l", "speed_r", "v_mps", "wall_contact", "x_m", "y_m", "yaw",
    )

    def __init__(self, robot_id: str, x: float, y: float, yaw: float, params: RobotParams,
                 rng: random.Random) -> None:
        self.id = robot_id
        self.params = params
        self.x_m = x
        self.y_m = y
        self.yaw = wrap_angle(yaw)
        self.rng = rng
        self.r_left = params.wheel_radius_m * (1.0 + params.radius_error_left)
        self.r_right = params.wheel_radius_m * (1.0 + params.radius_error_right)
        self.setpoint_l = 0.0
        self.setpoint_r = 0.0
        self.speed_l = 0.0
        self.speed_r = 0.0
        self.angle_l = 0.0
        self.angle_r = 0.0
        self.slip_l = 0.0
        self.slip_r = 0.0
        self.slip_until = -math.inf
        self.v_mps = 0.0
        self.omega = 0.0
        self.distance_m = 0.0
        self.blocked = False
        self.wall_contact = False


def _closest_on_segment(
    px: float, py: float, x1: float, y1: float, dx: float, dy: float, inv_len2: float
) -> tuple[float, float]:
    t = ((px - x1) * dx + (py - y1) * dy) * inv_len2
    t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
    return x1 + t * dx, y1 + t * dy


class World:
    """Differential-drive robots on a static map; pure physics, deterministic for a seed.

    Args:
        world_map: walls and round obstacles (default: an open floor).
        seed: seed of the slip noise; each robot draws from its own generator derived from it
            and its id, so adding a robot does not change the others' noise.

    Not thread-safe: one thread steps it (the
    :class:`~convoy_runtime.tools.sim.world_runner.WorldRunner` holds a lock around it).
    """

    def __init__(self, world_map: WorldMap | None = None, *, seed: int = 0) -> None:
        self.map = world_map if world_map is not None else open_floor()
        self._seed = seed
        # Precomputed per wall: start, direction, 1/|d|², bounding box.
        self._walls: list[tuple[float, float, float, float, float, float, float, float, float]]
        self._walls = []
        for wall in self.map.walls:
            dx = wall.x2_m - wall.x1_m
            dy = wall.y2_m - wall.y1_m
            self._walls.append((
                wall.x1_m, wall.y1_m, dx, dy, 1.0 / (dx * dx + dy * dy),
                min(wall.x1_m, wall.x2_m), max(wall.x1_m, wall.x2_m),
                min(wall.y1_m, wall.y2_m), max(wall.y1_m, wall.y2_m),
            ))
        self._circles = [(c.x_m, c.y_m, c.radius_m) for c in self.map.circles]
        self._robots: dict[str, _Robot] = {}
        self._order: list[_Robot] = []
        self._pair_contacts: set[tuple[str, str]] = set()
        self._min_radius_m = math.inf
        self.sim_time_s = 0.0
        """Simulated time since construction (s)."""
        self.collision_count = 0
        """Contact episodes begun so far (robot–robot and robot–wall)."""
        self.steps = 0
        """Calls of :meth:`step` so far."""

    # -- robots -------------------------------------------------------------------------------

    def add_robot(
        self, robot_id: str, *, x_m: float, y_m: float, yaw_rad: float = 0.0,
        params: RobotParams | None = None,
    ) -> None:
        """Place a robot, at rest with its encoders at zero.

        Raises:
            ConfigError: the id is taken, or the robot would overlap a wall, an obstacle or
                another robot (the message names it and the place).
        """
        if robot_id in self._robots:
            raise ConfigError(f"robot {robot_id!r} is already in the world")
        params = params if params is not None else RobotParams()
        rng = random.Random(f"{self._seed}/{robot_id}")
        robot = _Robot(robot_id, x_m, y_m, yaw_rad, params, rng)
        if self._wall_penetration(robot.x_m, robot.y_m, params.body_radius_m) is not None:
            raise ConfigError(
                f"robot {robot_id!r} at ({x_m}, {y_m}) overlaps a wall or obstacle of map "
                f"{self.map.name!r}"
            )
        for other in self._order:
            gap = math.hypot(other.x_m - robot.x_m, other.y_m - robot.y_m)
            if gap < params.body_radius_m + other.params.body_radius_m:
                raise ConfigError(
                    f"robot {robot_id!r} at ({x_m}, {y_m}) overlaps robot {other.id!r}"
                )
        self._robots[robot_id] = robot
        self._order.append(robot)
        self._min_radius_m = min(self._min_radius_m, params.body_radius_m)

    @property
    def robot_ids(self) -> tuple[str, ...]:
        """Ids of the robots, in the order they were added."""
        return tuple(r.id for r in self._order)

    def params(self, robot_id: str) -> RobotParams:
        """The physical parameters of ``robot_id``."""
        return self._robot(robot_id).params

    def _robot(self, robot_id: str) -> _Robot:
        try:
            return self._robots[robot_id]
        except KeyError:
            raise KeyError(f"no robot {robot_id!r} in the world; known: {self.robot_ids}") from None

    def set_wheel_setpoints(self, robot_id: str, left_radps: float, right_radps: float) -> None:
        """Command the motors of ``robot_id`` (wheel angular speeds, rad/s, forward positive)."""
        robot = self._robot(robot_id)
        robot.setpoint_l = float(left_radps)
        robot.setpoint_r = float(right_radps)

    def pose(self, robot_id: str) -> Pose2D:
        """True pose of ``robot_id`` (axle centre, map frame)."""
        robot = self._robot(robot_id)
        return Pose2D(x_m=robot.x_m, y_m=robot.y_m, yaw_rad=robot.yaw)

    def pose_tuple(self, robot_id: str) -> tuple[float, float, float]:
        """True pose as (x_m, y_m, yaw_rad), without building a message."""
        robot = self._robot(robot_id)
        return (robot.x_m, robot.y_m, robot.yaw)

    def twist(self, robot_id: str) -> Twist2D:
        """True body velocity of ``robot_id`` over the last step (m/s, rad/s)."""
        robot = self._robot(robot_id)
        return Twist2D(v_mps=robot.v_mps, omega_radps=robot.omega)

    def wheel_speeds_radps(self, robot_id: str) -> tuple[float, float]:
        """Actual (left, right) wheel angular speeds after the motor lag (rad/s)."""
        robot = self._robot(robot_id)
        return (robot.speed_l, robot.speed_r)

    def wheel_angles_rad(self, robot_id: str) -> tuple[float, float]:
        """Cumulative (left, right) wheel rotation since the start (rad, forward positive)."""
        robot = self._robot(robot_id)
        return (robot.angle_l, robot.angle_r)

    def encoder_counts(self, robot_id: str) -> tuple[int, int]:
        """Cumulative (left, right) encoder counts: floor of the wheel's turns × ticks_per_rev."""
        robot = self._robot(robot_id)
        scale = robot.params.ticks_per_rev / _TWO_PI
        return (math.floor(robot.angle_l * scale), math.floor(robot.angle_r * scale))

    def distance_m(self, robot_id: str) -> float:
        """Distance the body of ``robot_id`` travelled over the ground so far (m)."""
        return self._robot(robot_id).distance_m

    def in_contact(self, robot_id: str) -> bool:
        """Whether ``robot_id`` is in a contact episode (with a wall or a robot) now."""
        robot = self._robot(robot_id)
        return robot.wall_contact or any(robot_id in pair for pair in self._pair_contacts)

    def bodies(self) -> list[tuple[str, float, float, float]]:
        """(id, x_m, y_m, radius_m) of every robot body, for ray casting."""
        return [(r.id, r.x_m, r.y_m, r.params.body_radius_m) for r in self._order]

    # -- stepping -----------------------------------------------------------------------------

    def step(self, dt_s: float) -> list[Collision]:
        """Advance the world by ``dt_s`` seconds.

        Returns:
            The contact episodes that began during this step (usually empty).
        """
        if dt_s <= 0.0:
            return []
        robots = self._order
        # Ground travel of each wheel this step (its roll, scaled by its true radius and the
        # slip), then sub-steps small enough for contacts.
        travel = []
        max_move = 0.0
        for robot in robots:
            roll_l, roll_r = self._drive(robot, dt_s)
            d_l = roll_l * robot.r_left * (1.0 + robot.slip_l)
            d_r = roll_r * robot.r_right * (1.0 + robot.slip_r)
            travel.append((d_l, d_r))
            max_move = max(max_move, abs(d_l), abs(d_r))
        substeps = 1
        if max_move > 0.0 and self._min_radius_m < math.inf:
            substeps = max(1, math.ceil(max_move / (_MAX_SUBSTEP_FRACTION * self._min_radius_m)))
        moved = [0.0] * len(robots)
        turned = [0.0] * len(robots)
        for robot in robots:
            robot.blocked = False
        wall_hits: dict[str, tuple[float, float]] = {}
        pair_hits: dict[tuple[str, str], tuple[float, float]] = {}
        for _ in range(substeps):
            proposals = []
            for i, robot in enumerate(robots):
                d_l, d_r = travel[i]
                d_l /= substeps
                d_r /= substeps
                proposals.append(self._arc(robot, d_l, d_r))
            self._resolve(proposals, wall_hits, pair_hits)
            for i, robot in enumerate(robots):
                nx, ny, nyaw, blocked = proposals[i]
                moved[i] += math.hypot(nx - robot.x_m, ny - robot.y_m)
                turned[i] += wrap_angle(nyaw - robot.yaw)
                robot.x_m, robot.y_m, robot.yaw = nx, ny, nyaw
                robot.blocked = robot.blocked or blocked
        for i, robot in enumerate(robots):
            sign = 1.0 if (travel[i][0] + travel[i][1]) >= 0.0 else -1.0
            robot.v_mps = sign * moved[i] / dt_s
            robot.omega = turned[i] / dt_s
            robot.distance_m += moved[i]
        self.sim_time_s += dt_s
        self.steps += 1
        events = self._update_contacts(wall_hits, pair_hits)
        self.collision_count += len(events)
        return events

    def _drive(self, robot: _Robot, dt_s: float) -> tuple[float, float]:
        """Motor lag and limits, wheel angles (what the encoders see), slip draws.

        Returns:
            The (left, right) wheel rotation during the step (rad).
        """
        p = robot.params
        limit = p.max_wheel_speed_radps
        max_dw = p.max_wheel_accel_radps2 * dt_s
        # Exact discretisation of the first-order lag: stable for any dt.
        tau_s = p.motor_time_constant_s
        gain = 1.0 if tau_s <= 0.0 else -math.expm1(-dt_s / tau_s)
        rolls = [0.0, 0.0]
        for side in (0, 1):
            setpoint = robot.setpoint_l if side == 0 else robot.setpoint_r
            setpoint = max(-limit, min(limit, setpoint))
            speed = robot.speed_l if side == 0 else robot.speed_r
            dw = (setpoint - speed) * gain
            if -max_dw <= dw <= max_dw:
                new_speed = speed + dw
                # Exact integral of the exponential approach over the step.
                rolls[side] = setpoint * dt_s - dw * tau_s
            else:
                # Acceleration-limited: a linear ramp, whose integral is the trapezoid.
                new_speed = speed + (max_dw if dw > 0.0 else -max_dw)
                rolls[side] = 0.5 * (speed + new_speed) * dt_s
            if side == 0:
                robot.speed_l = new_speed
            else:
                robot.speed_r = new_speed
        robot.angle_l += rolls[0]
        robot.angle_r += rolls[1]
        if p.slip_sigma > 0.0 and self.sim_time_s >= robot.slip_until:
            robot.slip_l = robot.rng.gauss(0.0, p.slip_sigma)
            robot.slip_r = robot.rng.gauss(0.0, p.slip_sigma)
            robot.slip_until = self.sim_time_s + p.slip_correlation_s
        return (rolls[0], rolls[1])

    @staticmethod
    def _arc(robot: _Robot, d_l: float, d_r: float) -> tuple[float, float, float, bool]:
        """The pose after the wheels roll d_l and d_r over the ground (exact circular arc)."""
        d = 0.5 * (d_l + d_r)
        d_yaw = (d_r - d_l) / robot.params.wheel_base_m
        yaw = robot.yaw
        if abs(d_yaw) < 1e-9:
            mid = yaw + 0.5 * d_yaw
            nx = robot.x_m + d * math.cos(mid)
            ny = robot.y_m + d * math.sin(mid)
        else:
            radius = d / d_yaw
            nx = robot.x_m + radius * (math.sin(yaw + d_yaw) - math.sin(yaw))
            ny = robot.y_m - radius * (math.cos(yaw + d_yaw) - math.cos(yaw))
        return (nx, ny, wrap_angle(yaw + d_yaw), False)

    def _wall_penetration(self, x: float, y: float, radius: float) -> tuple[float, float] | None:
        """The contact point if a disc at (x, y) overlaps a wall or round obstacle, else None."""
        for x1, y1, dx, dy, inv, xmin, xmax, ymin, ymax in self._walls:
            if x + radius < xmin or x - radius > xmax or y + radius < ymin or y - radius > ymax:
                continue
            cx, cy = _closest_on_segment(x, y, x1, y1, dx, dy, inv)
            if (cx - x) ** 2 + (cy - y) ** 2 < radius * radius:
                return (cx, cy)
        for ox, oy, orad in self._circles:
            gap = math.hypot(x - ox, y - oy)
            if gap < radius + orad:
                scale = orad / gap if gap > 0.0 else 0.0
                return (ox + (x - ox) * scale, oy + (y - oy) * scale)
        return None

    def _wall_clearance(self, x: float, y: float, radius: float, within: float) -> bool:
        """Whether a disc at (x, y) is within ``within`` metres of any wall or obstacle."""
        reach = radius + within
        for x1, y1, dx, dy, inv, xmin, xmax, ymin, ymax in self._walls:
            if x + reach < xmin or x - reach > xmax or y + reach < ymin or y - reach > ymax:
                continue
            cx, cy = _closest_on_segment(x, y, x1, y1, dx, dy, inv)
            if (cx - x) ** 2 + (cy - y) ** 2 < reach * reach:
                return True
        return any(math.hypot(x - ox, y - oy) < reach + orad for ox, oy, orad in self._circles)

    def _resolve(
        self,
        proposals: list[tuple[float, float, float, bool]],
        wall_hits: dict[str, tuple[float, float]],
        pair_hits: dict[tuple[str, str], tuple[float, float]],
    ) -> None:
        """Stop every robot whose proposed move would penetrate a wall or another robot.

        A robot stopped by a wall moves up to it; one stopped by another robot keeps its
        position. Either may still turn on the spot (a disc turning in place never overlaps
        anything new). Current positions are contact-free and the part of a move kept is too,
        so the result is always contact-free. Contacts found are recorded in
        ``wall_hits`` (robot → contact point) and ``pair_hits`` (sorted id pair → point).
        """
        robots = self._order
        for i, robot in enumerate(robots):
            nx, ny, nyaw, _ = proposals[i]
            radius = robot.params.body_radius_m
            hit = self._wall_penetration(nx, ny, radius)
            if hit is not None:
                # Up to the wall, not short of it: the largest part of the move that stays
                # clear (bisection). Stopped a sub-step short instead, a robot pushing on with a
                # smaller step (a late tick, then an on-time one) would leave the contact's
                # release distance and hit again: one push, two contact episodes.
                dx, dy = nx - robot.x_m, ny - robot.y_m
                lo, hi = 0.0, 1.0
                for _ in range(_CONTACT_BISECTIONS):
                    mid = 0.5 * (lo + hi)
                    if self._wall_penetration(robot.x_m + mid * dx, robot.y_m + mid * dy,
                                              radius) is None:
                        lo = mid
                    else:
                        hi = mid
                proposals[i] = (robot.x_m + lo * dx, robot.y_m + lo * dy, nyaw, True)
                wall_hits.setdefault(robot.id, hit)
        n = len(robots)
        changed = n > 1
        while changed:
            changed = False
            for i in range(n):
                a = robots[i]
                for j in range(i + 1, n):
                    b = robots[j]
                    ax, ay, ayaw, a_stopped = proposals[i]
                    bx, by, byaw, b_stopped = proposals[j]
                    reach = a.params.body_radius_m + b.params.body_radius_m
                    if (ax - bx) ** 2 + (ay - by) ** 2 >= reach * reach:
                        continue
                    # Stop whoever moves towards the other; if neither alone does, both.
                    before = math.hypot(a.x_m - b.x_m, a.y_m - b.y_m)
                    stop_a = not a_stopped and math.hypot(ax - b.x_m, ay - b.y_m) < before
                    stop_b = not b_stopped and math.hypot(bx - a.x_m, by - a.y_m) < before
                    if not (stop_a or stop_b):
                        stop_a, stop_b = not a_stopped, not b_stopped
                    if stop_a:
                        proposals[i] = (a.x_m, a.y_m, ayaw, True)
                    if stop_b:
                        proposals[j] = (b.x_m, b.y_m, byaw, True)
                    share = a.params.body_radius_m / reach
                    point = (a.x_m + (b.x_m - a.x_m) * share, a.y_m + (b.y_m - a.y_m) * share)
                    pair_hits.setdefault((a.id, b.id) if a.id < b.id else (b.id, a.id), point)
                    changed = True

    def _update_contacts(
        self,
        wall_hits: dict[str, tuple[float, float]],
        pair_hits: dict[tuple[str, str], tuple[float, float]],
    ) -> list[Collision]:
        """Begin and end contact episodes; return the episodes that began this step.

        An episode begins when a move is stopped by the obstacle and ends once the bodies are
        :data:`CONTACT_RELEASE_M` apart, so pushing against a wall for a minute is one event.
        """
        events: list[Collision] = []
        now = self.sim_time_s
        for robot in self._order:
            hit = wall_hits.get(robot.id)
            if robot.wall_contact:
                if hit is None and not self._wall_clearance(
                    robot.x_m, robot.y_m, robot.params.body_radius_m, CONTACT_RELEASE_M
                ):
                    robot.wall_contact = False
            elif hit is not None:
                robot.wall_contact = True
                events.append(Collision(SimEventKind.COLLISION_WALL, (robot.id,), hit[0], hit[1], now))
        for pair in list(self._pair_contacts):
            if pair in pair_hits:
                continue
            a, b = self._robots[pair[0]], self._robots[pair[1]]
            reach = a.params.body_radius_m + b.params.body_radius_m + CONTACT_RELEASE_M
            if math.hypot(a.x_m - b.x_m, a.y_m - b.y_m) >= reach:
                self._pair_contacts.discard(pair)
        for pair, point in pair_hits.items():
            if pair not in self._pair_contacts:
                self._pair_contacts.add(pair)
                events.append(Collision(SimEventKind.COLLISION_ROBOT, pair, point[0], point[1], now))
        return events
