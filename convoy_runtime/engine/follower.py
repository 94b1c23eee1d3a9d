"""The follower's whole per-tick decision, one pure class stepped by every shell.

:class:`FollowerCore` owns a follower's guarded controller (history, law, guard) and its
:class:`~convoy_runtime.engine.manoeuvre.Manoeuvre`, and decides each tick what the robot
commands: nothing to track yet (brake), wait for a new predecessor's path to come by, the
law under the guard (every body of the fleet), the lateral offset of a join or a pull-out,
the stop of a leaver, the reference handed down the column, and when to report SETTLED.

It does no I/O and reads no clock: the robot agent's :class:`robots.follower.FollowerRole`
feeds it the predecessor's samples from the bus and steps it on the robot's monotonic clock;
the lockstep harnesses (:mod:`convoy_runtime.tools.sim.lockstep`,
:mod:`convoy_runtime.tools.sim.topology_lockstep`) feed it simulated broadcasts and step it on
simulated time. Both run this class, so a benchmark measures the code the robots run.

:class:`ControllerSpec` is the one place a follower's controller is built from configuration
(the agent's ``[control]``/``[geometry]``/``[safety]`` sections, or a lockstep scenario).
No numpy.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, NamedTuple

from convoy_runtime.engine.control.guard import Body
from convoy_runtime.engine.control.laws import (
    FollowerController,
    FollowerInputs,
    PathPoint,
    make_controller,
)
from convoy_runtime.engine.manoeuvre import (
    Manoeuvre,
    ManoeuvreLimits,
    join_ready,
    nearest_on_path,
    pull_out_wait_s,
    shifted_pose,
)
from protocols.messages import ConvoyTopology, TopologyMode

if TYPE_CHECKING:
    from convoy_runtime.engine.config import AgentSettings

__all__ = [
    "PULL_OUT_TIMEOUT_S",
    "REMEASURE_S",
    "SETTLED_REPEAT_S",
    "ControllerSpec",
    "FollowerCore",
    "FollowerStep",
    "FollowerTick",
]

SETTLED_REPEAT_S = 2.0
"""A SETTLED report is repeated this often until the topology's mode changes (s)."""
REMEASURE_S = 0.5
"""A follower waiting for its new predecessor's path to come by measures again this often (s)."""
PULL_OUT_TIMEOUT_S = 5.0
"""A leaver that has not reached its offset this long after tracking it brakes anyway (s)."""
MAX_TICK_S = 0.5
"""A tick later than this after the previous one counts as this long (s): rates and ramps
never jump after a pause."""

log = logging.getLogger("convoy.follower")


@dataclass(frozen=True, slots=True, kw_only=True)
class ControllerSpec:
    """Everything a follower's guarded controller is built from.

    The agent makes one from its settings (:meth:`from_settings`), a lockstep scenario from
    its own fields; :meth:`build` is the only call of
    :func:`~convoy_runtime.engine.control.make_controller` for a follower.
    """

    controller: str = "default"
    """Law name (:data:`~convoy_runtime.engine.control.CONTROLLER_NAMES`)."""
    delay_s: float
    """The time gap T (s)."""
    guard_distance_m: float
    """Centre-to-centre distance the guard keeps: the body-to-body safety distance plus two
    robot radii (m)."""
    v_max_mps: float
    omega_max_radps: float
    a_max_mps2: float
    alpha_max_radps2: float
    allow_reverse: bool | None = None
    stale_after_s: float | None = None
    """Predecessor data this old stops the robot (s; None: the guard's default)."""
    history_s: float | None = None
    """How much predecessor history to keep (s; None: 3 T + 30 s)."""
    follows: str | None = None
    """``"path"`` or ``"pose"`` (None: the law's choice)."""
    preview_s: float | None = None
    """How far ahead the default law reads the feed-forward (s; None: the law's default)."""
    params: Mapping[str, Any] = field(default_factory=dict)
    """More parameters by name (the law's gains, guard or history fields); they win."""

    @classmethod
    def from_settings(cls, settings: AgentSettings) -> ControllerSpec:
        """The controller a robot's configuration asks for."""
        c, g = settings.control, settings.geometry
        return cls(
            controller=c.controller,
            delay_s=c.delay_s,
            # The guard works centre to centre; the config's safety distance is body to body.
            guard_distance_m=c.safety_distance_m + 2.0 * g.radius_m,
            v_max_mps=g.max_v_mps,
            omega_max_radps=g.max_omega_radps,
            a_max_mps2=g.max_accel_mps2,
            alpha_max_radps2=g.max_alpha_radps2,
            stale_after_s=settings.safety.predecessor_hold_s,
            history_s=c.history_s,
            follows=c.follows,
            params={"k1": c.k1, "k2": c.k2} if c.controller == "paper" else {},
        )

    def build(self, **overrides: Any) -> FollowerController:
        """A new controller (empty history); ``overrides`` win over every field.

        Raises:
            ConfigError: unknown controller or parameter, or an invalid value.
        """
        params: dict[str, Any] = {
            "delay_s": self.delay_s,
            "safety_distance_m": self.guard_distance_m,
            "v_max_mps": self.v_max_mps,
            "omega_max_radps": self.omega_max_radps,
            "a_max_mps2": self.a_max_mps2,
            "alpha_max_radps2": self.alpha_max_radps2,
            "allow_reverse": self.allow_reverse,
            "stale_after_s": self.stale_after_s,
            "max_duration_s": self.history_s,
            "follows": self.follows,
        }
        if self.controller == "default":
            params["preview_s"] = self.preview_s
        params.update(self.params)
        params.update(overrides)
        return make_controller(self.controller, **params)


class FollowerTick(NamedTuple):
    """What a follower knows at one control tick."""

    x_m: float
    y_m: float
    yaw_rad: float
    v_mps: float
    omega_radps: float
    """The robot's own pose estimate and speeds."""
    now_s: float
    """The robot's own clock (monotonic, s): paces re-measuring and SETTLED reports."""
    t_s: float | None
    """Now on the predecessor's time line (s); None while the clocks are not mapped yet."""
    bodies: Sequence[Body] = ()
    """Every other robot of the fleet this robot knows of, for the collision guard."""
    extra_gap_m: float = 0.0
    """DEGRADED widens the gap: the guard sees the robot ahead as this much closer (m)."""


class FollowerStep(NamedTuple):
    """What a follower does at one tick."""

    v_mps: float
    omega_radps: float
    """The guarded command."""
    reference: PathPoint | None
    """The path point the robot stands on, handed down the column with its pose (None: the
    law did not run, or the robot is not on the point it steered to)."""
    gap_m: float | None
    """Centre-to-centre distance to the predecessor's newest pose (None: no data yet)."""
    held: bool
    """The guard lowered the law's speed (gap or body)."""
    settled: bool
    """Report SETTLED to the authority now (a JOINING or LEAVING manoeuvre is done; repeated
    every :data:`SETTLED_REPEAT_S` until the topology's mode changes)."""


_MOVING = (TopologyMode.JOINING, TopologyMode.LEAVING)
# The named tuples built at every tick are built with tuple.__new__ and all their fields in
# order: a named tuple's own constructor is a Python function, which costs about as much again.
_new = tuple.__new__


class FollowerCore:
    """One follower's decision, tick by tick; which robot it follows can change at any time.

    Args:
        spec: how to build the controller (rebuilt empty at every :meth:`retarget`).
        limits: the manoeuvre's rates.
        **overrides: controller parameters that win over ``spec`` (a benchmark's variants).

    Feed every predecessor sample to :meth:`add`; set :attr:`backfilled` once the
    predecessor's stored history has been added (a shell that has none sets it at once);
    call :meth:`step` at the control rate.
    """

    def __init__(self, spec: ControllerSpec, *, limits: ManoeuvreLimits | None = None,
                 **overrides: Any) -> None:
        self.spec = spec
        self._overrides = overrides
        self.controller = spec.build(**overrides)
        self.manoeuvre = Manoeuvre(delay_s=spec.delay_s, limits=limits)
        self.mode: TopologyMode | None = None
        """This robot's state in the topology (None: no topology, or in no column)."""
        self.topology_version = 0
        """Version of the topology the mode was taken from (what SETTLED names)."""
        self.predecessor: str | None = None
        """Who this core tracks (for the log; the shells route the samples)."""
        self.backfilled = False
        """The predecessor's stored history is in (a gap is measured only on it)."""
        self._had_target = False
        self._measure = False
        self._waiting = False
        self._next_measure_s = -math.inf
        self._fresh_guard = False
        self._wait_s = 0.0
        self._stop_v_mps: float | None = None
        self._in_place_s = 0.0
        self._settled_sent_s: float | None = None
        self._last_now_s: float | None = None

    # -- what the robot follows -------------------------------------------------------------

    def apply_topology(self, topo: ConvoyTopology, robot: str) -> str | None:
        """Take ``robot``'s mode and manoeuvre from a (newer) topology; returns the robot it
        is to follow (None: it leads or is in no column). The shell then :meth:`retarget` s."""
        target, skipped = topo.target_of(robot)
        mode = topo.mode_of(robot)
        joining_now = mode is TopologyMode.JOINING and self.mode is not TopologyMode.JOINING
        self.mode = mode
        self.topology_version = topo.version
        self._settled_sent_s = None
        leaving = mode is TopologyMode.LEAVING
        self.manoeuvre.aim(gaps=skipped + 1,
                           offset_m=topo.pull_out_m.get(robot, 0.0) if leaving else 0.0,
                           stop=leaving)
        if not leaving:
            self._stop_v_mps = None
            self._in_place_s = 0.0
        if joining_now:
            self._measure = True
            self._next_measure_s = -math.inf
        self._wait_s = pull_out_wait_s(topo, robot, self.manoeuvre.limits)
        return target

    def retarget(self, predecessor: str | None) -> None:
        """Track ``predecessor`` from now on, starting from an empty history.

        The first predecessor is taken at the configured gap (the column is formed at start);
        a later one at the gap the robot really has to it, measured on its history and closed
        smoothly."""
        if predecessor is not None:
            self._measure = self._measure or self._had_target
            self._had_target = True
        self.predecessor = predecessor
        self.controller = self.spec.build(**self._overrides)
        # The new guard's rate limits start from the robot's speed at its first step.
        self._fresh_guard = True
        self.backfilled = False
        self._waiting = False
        self._next_measure_s = -math.inf

    def add(self, t_s: float, x_m: float, y_m: float, yaw_rad: float, v_mps: float = 0.0,
            omega_radps: float = 0.0, reference: PathPoint | None = None,
            reference_t_s: float | None = None) -> bool:
        """One predecessor sample (its clock), as :meth:`FollowerController.add`."""
        return self.controller.add(t_s, x_m, y_m, yaw_rad, v_mps, omega_radps, reference,
                                   reference_t_s)

    def reset_guard(self, v_mps: float = 0.0, omega_radps: float = 0.0) -> None:
        """Restart the guard's rate limits from this command (after a stop or a resume)."""
        self.controller.guard.reset(v_mps=v_mps, omega_radps=omega_radps)
        self._fresh_guard = False

    @property
    def waiting(self) -> bool:
        """Standing until the new predecessor's path comes by (or its gap is measured)."""
        return self._measure

    # -- the tick ---------------------------------------------------------------------------

    def step(self, tick: FollowerTick) -> FollowerStep:
        """The command for this tick."""
        # Every follower steps this at every tick: the tick is unpacked once, min()/max() are
        # written out (`b if b < a else a` is min(a, b)) and the named tuples are built
        # positionally (by keyword costs half as much again), the ones of a driving tick
        # with _new.
        x_m, y_m, yaw_rad, v_mps, omega_radps, now_s, t_pred, bodies, extra_gap_m = tick
        last = self._last_now_s
        self._last_now_s = now_s
        if last is None:
            dt_s = 0.0
        else:
            dt_s = now_s - last
            dt_s = dt_s if dt_s > 0.0 else 0.0
            dt_s = dt_s if dt_s < MAX_TICK_S else MAX_TICK_S
        ctrl = self.controller
        newest = ctrl.newest_sample
        if t_pred is None or newest is None:
            v, w = self._brake(tick, dt_s)
            return FollowerStep(v, w, None, None, False, False)
        if self._fresh_guard:
            ctrl.guard.reset(v_mps=v_mps, omega_radps=omega_radps)
            self._fresh_guard = False
        man = self.manoeuvre
        # The gap is measured on the backfilled history: on the first live poses alone the
        # nearest point would be the predecessor's newest one.
        if self._measure and self.backfilled and len(ctrl.history) >= 2 and (
                now_s >= self._next_measure_s):
            self._take_measure(tick, t_pred)
        dx = newest[1] - x_m
        dy = newest[2] - y_m
        centre_m = math.hypot(dx, dy)
        if self._measure:
            # Not on the new predecessor's path yet: stand (and measure again) until it is.
            ctrl.guard.reset(v_mps=v_mps if v_mps > 0.0 else 0.0, omega_radps=omega_radps)
            v, w = self._brake(tick, dt_s)
            return FollowerStep(v, w, None, centre_m, False, False)
        if man.hold_s or man.delay_s != man.target_delay_s or (
                man.offset_m != man.target_offset_m):
            man.step(dt_s)
        delay_s = man.delay_s
        ctrl.law.delay_s = 1e-3 if delay_s < 1e-3 else delay_s
        ahead = dx * math.cos(yaw_rad) + dy * math.sin(yaw_rad) > 0.0
        gap_in = centre_m - extra_gap_m if ahead else None
        offset = man.offset_m
        if offset == 0.0:
            x, y, yaw = x_m, y_m, yaw_rad
        else:
            # The law tracks the path shifted by the manoeuvre's lateral offset.
            x, y, yaw = shifted_pose(x_m, y_m, yaw_rad, offset)
        cmd = ctrl.step(_new(FollowerInputs, (x, y, yaw, v_mps, omega_radps, gap_in)), t_pred,
                        bodies=bodies, pose=(x_m, y_m, yaw_rad))
        v, w, held = cmd.v_mps, cmd.omega_radps, cmd.gap_limited
        # The law saw the pose shifted by the manoeuvre's offset: hand the point down only if
        # the robot itself is on it.
        ref = cmd.reference if offset == 0.0 else ctrl.near(cmd.reference, x_m, y_m)
        if man.stop:
            v, w = self._leave(tick, t_pred, dt_s, v, w, cmd.v_mps)
        settled = self.mode in _MOVING and self._settled_due(tick)
        return _new(FollowerStep, (v, w, ref, centre_m, held, settled))

    def _brake(self, tick: FollowerTick, dt_s: float) -> tuple[float, float]:
        """The robot's speed ramped down at the guard's deceleration (nothing to track yet)."""
        v0 = tick.v_mps
        if v0 <= 0.0:
            return 0.0, 0.0
        v = max(0.0, v0 - self.controller.guard.limits.a_max_mps2 * dt_s)
        return v, tick.omega_radps * v / v0

    def _leave(self, tick: FollowerTick, t_pred: float, dt_s: float, v: float, w: float,
               v_law: float) -> tuple[float, float]:
        """A leaver: once it has pulled out (or tracked its offset too long), brake to a stop
        at the manoeuvre's deceleration."""
        man = self.manoeuvre
        if man.in_place:
            self._in_place_s += dt_s
        else:
            self._in_place_s = 0.0
            return v, w
        if not (self._stop_v_mps is not None or self._in_place_s > PULL_OUT_TIMEOUT_S
                or self._pulled_out(tick, t_pred)):
            return v, w
        prev = tick.v_mps if self._stop_v_mps is None else self._stop_v_mps
        self._stop_v_mps = max(0.0, prev - man.limits.decel_mps2 * dt_s)
        v = min(v, self._stop_v_mps)
        w *= v / v_law if v_law > 1e-6 else 0.0
        return v, w

    def _take_measure(self, tick: FollowerTick, t_pred: float) -> None:
        """Measure the gap and offset to the new predecessor's path; keep measuring while
        that path does not pass near enough (:func:`join_ready`)."""
        man = self.manoeuvre
        point = nearest_on_path(self.controller.history, tick.x_m, tick.y_m, t_pred)
        # A joiner drives onto the path only near it and one time gap behind its predecessor;
        # a robot re-targeting inside the column opens or closes its gap from wherever it is
        # (its new predecessor is ahead on the same path), once that robot has passed it.
        joining = self.mode is TopologyMode.JOINING
        if not join_ready(point, reach_m=man.limits.join_reach_m if joining else math.inf,
                          min_delay_s=man.base_delay_s if joining else 0.0):
            self._next_measure_s = tick.now_s + REMEASURE_S
            if not self._waiting:
                self._waiting = True
                log.info("waiting for the path of %s to come by (nearest %s)",
                         self.predecessor, "none" if point is None else
                         f"{point.distance_m:.2f} m, {point.delay_s:.2f} s")
            return
        assert point is not None
        self._waiting = False
        man.start(delay_s=point.delay_s, offset_m=point.offset_m, hold_s=self._wait_s)
        log.info("gap to %s: %.2f s, lateral offset %.2f m", self.predecessor,
                 point.delay_s, point.offset_m)
        self._measure = False

    def _pulled_out(self, tick: FollowerTick, t_pred: float) -> bool:
        """Whether the robot itself (not only its reference) stands at its pull-out offset."""
        man = self.manoeuvre
        hist = self.controller.history
        if len(hist) < 2:
            return True
        m_ref = hist.moving_time_at(t_pred) - man.delay_s
        ref = hist.smoothed_at(hist.time_at_moving_time(m_ref))
        offset = (-math.sin(ref.yaw_rad) * (tick.x_m - ref.x_m)
                  + math.cos(ref.yaw_rad) * (tick.y_m - ref.y_m))
        return abs(offset) >= abs(man.target_offset_m) - man.limits.pulled_out_tol_m

    def _settled_due(self, tick: FollowerTick) -> bool:
        """Whether to tell the authority now that a JOINING or LEAVING manoeuvre is done."""
        mode = self.mode
        if mode is TopologyMode.JOINING:
            done = self.manoeuvre.in_place
        elif mode is TopologyMode.LEAVING:
            done = self.manoeuvre.in_place and abs(tick.v_mps) < (
                self.manoeuvre.limits.stopped_mps)
        else:
            return False
        sent = self._settled_sent_s
        if not done or (sent is not None and tick.now_s - sent < SETTLED_REPEAT_S):
            return False
        self._settled_sent_s = tick.now_s
        return True
