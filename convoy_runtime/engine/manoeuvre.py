"""The follower's side of a topology change: gap and lateral offset that move at bounded rates,
and where a robot stands on the path it is to join.

Pure, no I/O, no numpy: the agent's follower (:mod:`robots.follower`) and the topology
lockstep (:mod:`convoy_runtime.tools.sim.topology_lockstep`) use these same functions. The
authority that decides the changes is :mod:`convoy_runtime.engine.topology`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from convoy_runtime.engine.control.history import PoseHistory
from protocols.geometry import wrap_angle
from protocols.messages import ConvoyTopology, TopologyMode

__all__ = [
    "NEAREST_MAX_STEPS",
    "Manoeuvre",
    "ManoeuvreLimits",
    "PathPosition",
    "join_ready",
    "measure_on_path",
    "nearest_on_path",
    "pull_out_wait_s",
    "shifted_pose",
]


# ------------------------------------------------------------------------------------------
# The follower's side: gap and lateral offset that move at bounded rates
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class ManoeuvreLimits:
    """How fast a follower's time gap and lateral offset may move."""

    gap_rate: float = 0.3
    """Time gap change per second (s/s): the reference runs at (1 ± this) times the
    predecessor's speed, so closing a gap never asks for more than 1.3 × its speed."""
    lateral_mps: float = 0.1
    """Lateral speed of the offset a joiner or leaver tracks the path at (m/s)."""
    decel_mps2: float = 0.2
    """Deceleration of a leaver once it has pulled out (m/s²)."""
    stopped_mps: float = 0.01
    """Below this a leaver counts as stopped (m/s)."""
    pulled_out_tol_m: float = 0.03
    """A leaver brakes once it is this close to its pull-out offset (its own position, not
    only the offset it tracks: it lags that, and stopping early leaves it too near the lane)."""
    join_reach_m: float = 0.6
    """A follower starts onto a new predecessor's path only when that path passes this close
    (m); it stands and waits otherwise (:func:`join_ready`)."""


class Manoeuvre:
    """The time gap and lateral offset one follower keeps to its target, moving at bounded
    rates toward the ones the topology asks for.

    Args:
        delay_s: the convoy's time gap T (s).
        limits: the rates.
    """

    def __init__(self, *, delay_s: float, limits: ManoeuvreLimits | None = None) -> None:
        self.base_delay_s = float(delay_s)
        self.limits = limits or ManoeuvreLimits()
        self.delay_s = self.base_delay_s
        self.target_delay_s = self.base_delay_s
        self.offset_m = 0.0
        self.target_offset_m = 0.0
        self.stop = False
        """After the offset is reached, come to a stop (a leaver)."""
        self.hold_s = 0.0

    def start(self, *, delay_s: float, offset_m: float, hold_s: float = 0.0) -> None:
        """Start from the gap and offset the robot has to its (new) target; the gap starts
        to move only after ``hold_s`` (s), the time a robot in between needs to pull out."""
        self.delay_s = max(0.0, float(delay_s))
        self.offset_m = float(offset_m)
        self.hold_s = max(0.0, float(hold_s))

    def aim(self, *, gaps: int = 1, offset_m: float = 0.0, stop: bool = False) -> None:
        """Keep ``gaps`` time gaps to the target, at lateral ``offset_m``; ``stop`` after."""
        self.target_delay_s = self.base_delay_s * gaps
        self.target_offset_m = float(offset_m)
        self.stop = stop

    def step(self, dt_s: float) -> None:
        """Move the gap and offset toward their targets for ``dt_s`` seconds."""
        lim = self.limits
        held = min(self.hold_s, dt_s)
        self.hold_s -= held
        d = self.target_delay_s - self.delay_s
        step = lim.gap_rate * (dt_s - held)
        self.delay_s += max(-step, min(step, d))
        o = self.target_offset_m - self.offset_m
        step = lim.lateral_mps * dt_s
        self.offset_m += max(-step, min(step, o))

    @property
    def in_place(self) -> bool:
        """Gap and offset have reached their targets."""
        return (abs(self.delay_s - self.target_delay_s) < 1e-6
                and abs(self.offset_m - self.target_offset_m) < 1e-6)


def pull_out_wait_s(topo: ConvoyTopology, robot: str, limits: ManoeuvreLimits) -> float:
    """How long ``robot`` must keep its gap before closing it: the time the LEAVING robots
    between it and its target need to pull out of the lane (s)."""
    found = topo.locate(robot)
    target, _ = topo.target_of(robot)
    if found is None or target is None:
        return 0.0
    column, index = found
    between = column.robots[column.robots.index(target) + 1:index]
    offsets = [abs(topo.pull_out_m.get(r, 0.0)) for r in between
               if topo.modes.get(r) is TopologyMode.LEAVING]
    return max(offsets, default=0.0) / limits.lateral_mps


def measure_on_path(history: PoseHistory, x_m: float, y_m: float, t_s: float, *,
                    step_s: float = 0.05) -> tuple[float, float] | None:
    """Where a robot stands relative to its predecessor's stored path.

    Returns ``(delay_s, offset_m)``: the predecessor's moving time from the path point nearest
    the robot to now ``t_s`` (on the predecessor's time line), and the robot's signed lateral
    distance to the path there (m, + = left). When the nearest point is the predecessor's
    newest one (it has not passed the robot yet) the delay is 0. None when the history is empty.
    """
    found = nearest_on_path(history, x_m, y_m, t_s, step_s=step_s)
    return None if found is None else (found.delay_s, found.offset_m)


@dataclass(frozen=True, slots=True)
class PathPosition:
    """Where a robot stands relative to its predecessor's stored path (:func:`nearest_on_path`)."""

    delay_s: float
    """The predecessor's moving time from the nearest path point to now (s)."""
    offset_m: float
    """Signed lateral distance to the path at that point (m, + = left)."""
    distance_m: float
    """Straight-line distance from the robot to that point (m)."""
    newest: bool
    """The nearest point is the predecessor's newest one: it has not passed the robot."""


NEAREST_MAX_STEPS = 1000
""":func:`nearest_on_path` looks at no more points than this (a tick's worth of work): a
history that spans longer than ``NEAREST_MAX_STEPS * step_s`` (a sample stamped far from the
others) is searched with a coarser step."""


def nearest_on_path(history: PoseHistory, x_m: float, y_m: float, t_s: float, *,
                    step_s: float = 0.05) -> PathPosition | None:
    """The point of the predecessor's stored path nearest (x_m, y_m), searched every
    ``step_s`` of its history (coarser past :data:`NEAREST_MAX_STEPS` points), with the gap
    and offset of :func:`measure_on_path`."""
    oldest, newest = history.oldest_t_s, history.newest_t_s
    if oldest is None or newest is None:
        return None
    best_t, best_d2, best_k = newest, math.inf, 0
    span_s = newest - oldest
    step_s = max(step_s, span_s / NEAREST_MAX_STEPS)
    n = max(1, min(NEAREST_MAX_STEPS, int(span_s / step_s)))
    for k in range(n + 1):
        t = newest - k * step_s
        p = history.at(t)
        d2 = (p.x_m - x_m) ** 2 + (p.y_m - y_m) ** 2
        if d2 < best_d2:
            best_t, best_d2, best_k = t, d2, k
    p = history.at(best_t)
    offset = -math.sin(p.yaw_rad) * (x_m - p.x_m) + math.cos(p.yaw_rad) * (y_m - p.y_m)
    delay = max(0.0, history.moving_time_at(t_s) - history.moving_time_at(best_t))
    return PathPosition(delay, offset, math.sqrt(best_d2), best_k == 0)


def join_ready(point: PathPosition | None, *, reach_m: float, min_delay_s: float) -> bool:
    """Whether a follower may start onto its (new) predecessor's path from ``point``.

    It may when the stored path passes within ``reach_m`` of it (so it drives along that path
    from its nearest point, never straight at a point far away, e.g. across a loop) and the
    predecessor drove at least ``min_delay_s`` of moving time since that point (it has passed
    and is far enough ahead). Until then the follower stands and measures again: a robot far
    behind its new predecessor waits until that robot's path comes by again.
    """
    if point is None or point.newest:
        return False
    return point.distance_m <= reach_m and point.delay_s >= min_delay_s


def shifted_pose(x_m: float, y_m: float, yaw_rad: float, offset_m: float
                 ) -> tuple[float, float, float]:
    """The pose a law must see so that it steers the robot onto the path shifted left by
    ``offset_m``: the robot's pose moved right by the offset."""
    return (x_m + offset_m * math.sin(yaw_rad), y_m - offset_m * math.cos(yaw_rad),
            wrap_angle(yaw_rad))


# ------------------------------------------------------------------------------------------
# The bus shell
# ------------------------------------------------------------------------------------------
