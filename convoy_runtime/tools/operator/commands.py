"""Operator orders: ``convoy estop / hold / resume / pose`` and ``convoy goal``.

An order is published on the fleet's ``operator`` (or ``goals``) key and then *confirmed*: the
tool watches the robots' statuses (or the planner's goal status) and re-sends the order every
:data:`RESEND_S` until every addressed robot shows it or the timeout passes. The orders are
idempotent, so a repeat is harmless, and a lost first sample (a link hiccup, a router restart)
does not leave the operator believing a robot stopped when it did not.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from convoy_runtime.engine.bus import Bus, Received
from convoy_runtime.tools.operator import OperatorError
from convoy_runtime.tools.operator.status import StatusBoard
from protocols.geometry import wrap_angle
from protocols.keys import fleet_key
from protocols.messages import (
    Goal,
    GoalList,
    GoalState,
    GoalStatus,
    OperatorAction,
    OperatorCommand,
    Pose2D,
)

RESEND_S = 0.5
"""An unconfirmed order is sent again this often."""
DISCOVERY_S = 1.0
"""How long to collect presence and statuses before deciding whom an order addresses (statuses
come at 2 Hz)."""
DEFAULT_GOALS = "room"
"""The shipped map whose ``[[goal]]`` tables name the goals when no file is given."""

_STOPPED = {"ESTOP"}
_HELD = {"HOLD", "ESTOP"}


def _confirms(action: OperatorAction, state: str) -> bool:
    if action is OperatorAction.ESTOP:
        return state in _STOPPED
    if action is OperatorAction.HOLD:
        return state in _HELD
    return state not in _HELD


@dataclass
class OrderResult:
    """Who took an operator order. ``absent``: named robots that are not present."""

    action: OperatorAction
    confirmed: list[str] = field(default_factory=list)
    unconfirmed: list[str] = field(default_factory=list)
    absent: list[str] = field(default_factory=list)
    sends: int = 0
    elapsed_s: float = 0.0

    @property
    def ok(self) -> bool:
        """Every addressed robot confirmed, and at least one was addressed."""
        return bool(self.confirmed) and not self.unconfirmed and not self.absent


def send_order(
    bus: Bus,
    fleet: str,
    action: OperatorAction,
    *,
    targets: tuple[str, ...] = (),
    reason: str = "",
    timeout_s: float = 3.0,
    stop: threading.Event | None = None,
) -> OrderResult:
    """Publish an :class:`OperatorCommand` and wait until the addressed robots show it.

    ``targets`` empty addresses every robot of the fleet (those present are checked). An
    emergency stop is published *before* anything is waited for.
    """
    key = fleet_key(fleet, "operator")
    cmd_reason = reason or f"operator {action.value} (convoy {action.value})"
    result = OrderResult(action)
    started = time.monotonic()
    with StatusBoard(bus, fleet) as board:
        seq = 0

        def send() -> None:
            nonlocal seq
            bus.publish(key, OperatorCommand(action=action, targets=targets, reason=cmd_reason,
                                             seq=seq, sender=bus.node_id))
            seq += 1
            result.sends += 1

        send()
        sent_at = time.monotonic()
        if targets:
            board.wait_for(list(targets), timeout_s=DISCOVERY_S)
        else:
            # Nobody named: give presence (history) and the first statuses a moment.
            (stop or threading.Event()).wait(DISCOVERY_S)
        last_send = sent_at
        while True:
            now = time.monotonic()
            snap = board.snapshot()
            addressed = list(targets) if targets else [r.robot_id for r in snap.robots]
            confirmed: list[str] = []
            pending: list[str] = []
            for rid in addressed:
                row = snap.row(rid)
                fresh = (row is not None and row.state is not None
                         and row.status_age_s is not None
                         and row.status_age_s < now - sent_at)
                ok = fresh and row is not None and _confirms(action, row.state or "")
                (confirmed if ok else pending).append(rid)
            result.confirmed = confirmed
            result.absent = snap.absent(list(targets)) if targets else []
            result.unconfirmed = [r for r in pending if r not in result.absent]
            if (addressed and not pending) or now - started >= timeout_s or (
                    stop is not None and stop.is_set()):
                break
            if now - last_send >= RESEND_S:
                send()
                last_send = now
            time.sleep(0.05)
    result.elapsed_s = time.monotonic() - started
    return result


POSE_TOLERANCE_M = 0.05
POSE_TOLERANCE_RAD = 0.05
"""A pose order is confirmed by a status whose pose is this close to the one sent."""


@dataclass
class PoseResult:
    """What came of a pose order: confirmed (the robot's status shows the pose and no
    ``pose:unknown``), and the robot's last state and faults as its status said."""

    robot: str
    confirmed: bool = False
    present: bool = False
    state: str | None = None
    faults: tuple[str, ...] = ()
    sends: int = 0
    elapsed_s: float = 0.0


def send_pose(bus: Bus, fleet: str, robot: str, pose: Pose2D | None, *, reason: str = "",
              timeout_s: float = 3.0) -> PoseResult:
    """Tell ``robot`` where it stands (``pose``; None: its configured initial pose) and wait
    until its status shows it. Re-sent every :data:`RESEND_S` (a pose order is idempotent
    while the robot stands; a moving robot ignores it)."""
    key = fleet_key(fleet, "operator")
    result = PoseResult(robot)
    started = time.monotonic()
    with StatusBoard(bus, fleet) as board:
        last_send = -math.inf
        sent_at = started
        while True:
            now = time.monotonic()
            if now - last_send >= RESEND_S:
                bus.publish(key, OperatorCommand(
                    action=OperatorAction.POSE, targets=(robot,), pose=pose,
                    reason=reason or "operator pose (convoy pose)", seq=result.sends,
                    sender=bus.node_id))
                if result.sends == 0:
                    sent_at = now
                result.sends += 1
                last_send = now
            row = board.snapshot().row(robot)
            if row is not None:
                result.present = row.present
                result.state, result.faults = row.state, row.faults
                fresh = row.status_age_s is not None and row.status_age_s < now - sent_at
                if fresh and "pose:unknown" not in row.faults and _at(row, pose):
                    result.confirmed = True
                    break
            if now - started >= timeout_s:
                break
            time.sleep(0.05)
    result.elapsed_s = time.monotonic() - started
    return result


def _at(row: object, pose: Pose2D | None) -> bool:
    if pose is None:
        return True
    x, y, yaw = (getattr(row, name) for name in ("x_m", "y_m", "yaw_rad"))
    if x is None or y is None or yaw is None:
        return False
    return (math.hypot(x - pose.x_m, y - pose.y_m) <= POSE_TOLERANCE_M
            and abs(wrap_angle(yaw - pose.yaw_rad)) <= POSE_TOLERANCE_RAD)


# -- goals --------------------------------------------------------------------------------------


def load_goal_table(source: str | Path = DEFAULT_GOALS) -> dict[str, Goal]:
    """The named goals of a goals file or world map file (its ``[[goal]]`` tables).

    ``source`` is a path, or the name of a shipped map (``room``).

    Raises:
        ConfigError: the file is missing or invalid (the message names the key).
    """
    from convoy_runtime.tools.sim.world_map import load_map, shipped_maps

    text = str(source)
    path = shipped_maps().get(text, Path(text))
    world = load_map(path)
    return {g.name: g for g in world.goals}


def goals_by_name(names: list[str], source: str | Path = DEFAULT_GOALS) -> GoalList:
    """A :class:`GoalList` of the goals called ``names`` in ``source``, in that order.

    Raises:
        OperatorError: a name is not in the file (the message lists the known ones).
        ConfigError: the file is missing or invalid.
    """
    table = load_goal_table(source)
    unknown = [n for n in names if n not in table]
    if unknown:
        raise OperatorError(f"no goal {', '.join(map(repr, unknown))} in {source}; known: "
                            f"{', '.join(sorted(table)) or '(none)'}")
    return GoalList(goals=tuple(table[n] for n in names), sender="operator")


def goals_from_xy(points: list[str], *, tolerance_m: float = 0.2) -> GoalList:
    """A :class:`GoalList` from ``"x,y"`` strings (metres, map frame), named ``P1, P2, ...``.

    Raises:
        OperatorError: a point is not two finite numbers separated by a comma.
    """
    goals = []
    for i, text in enumerate(points, start=1):
        parts = text.split(",")
        try:
            if len(parts) != 2:
                raise ValueError(text)
            x_m, y_m = float(parts[0]), float(parts[1])
            goals.append(Goal(name=f"P{i}", x_m=x_m, y_m=y_m, tolerance_m=tolerance_m))
        except ValueError:
            raise OperatorError(f"--xy {text!r}: write a point as X,Y in metres, e.g. 1.0,2.5"
                                ) from None
    return GoalList(goals=tuple(goals), sender="operator")


@dataclass
class GoalResult:
    """Whether the planner took a goal list: it reported the first goal active (or reached)."""

    accepted: bool
    offboard_present: bool
    sends: int
    state: str | None = None
    reason: str = ""


def send_goals(bus: Bus, fleet: str, goals: GoalList, *, timeout_s: float = 3.0) -> GoalResult:
    """Publish ``goals`` and wait for the planner's :class:`GoalStatus` on the first goal."""
    if not goals.goals:
        raise OperatorError("no goal given: name goals (convoy goal A B) or give --xy X,Y")
    first = goals.goals[0].name
    seen: list[GoalStatus] = []
    lock = threading.Lock()

    def on_status(rec: Received[GoalStatus]) -> None:
        if rec.msg.goal_name == first:
            with lock:
                seen.append(rec.msg)

    sub = bus.subscribe(fleet_key(fleet, "goal_status"), GoalStatus, on_status)
    key = fleet_key(fleet, "goals")
    sends = 0
    started = time.monotonic()
    try:
        while True:
            bus.publish(key, goals.model_copy(update={"seq": sends, "sender": bus.node_id}))
            sends += 1
            deadline = time.monotonic() + RESEND_S
            while time.monotonic() < deadline:
                with lock:
                    if seen:
                        break
                time.sleep(0.05)
            with lock:
                if seen or time.monotonic() - started >= timeout_s:
                    break
        offboard = bool(bus.present(fleet_key(fleet, "offboard/alive"), timeout_s=0.5))
    finally:
        sub.close()
    if not seen:
        return GoalResult(False, offboard, sends)
    last = seen[-1]
    accepted = last.state in (GoalState.ACTIVE, GoalState.REACHED)
    return GoalResult(accepted, offboard, sends, last.state.value, last.reason)


__all__ = [
    "GoalResult",
    "OrderResult",
    "goals_by_name",
    "goals_from_xy",
    "load_goal_table",
    "send_goals",
    "send_order",
]
