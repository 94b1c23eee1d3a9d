"""Follower control laws and the guarded controller the agent and the benchmark step.

Every law maps (predecessor history, own pose, time on the predecessor's time line) to a raw
``(v, omega)``; :class:`FollowerController` wraps a law, the predecessor's
:class:`~convoy_runtime.engine.control.history.PoseHistory` and one
:class:`~convoy_runtime.engine.control.guard.SafetyGuard`, so every law runs under the same distance
guard and saturation. Laws by name (:func:`make_controller`):

``paper``
    The paper's law (4)/(5) exactly: reference = predecessor pose at ``t - T``;
    ``v = k1((x*-x)cos θ + (y*-y)sin θ)``, ``ω = k2 wrap(θ*-θ)``.
``direct``
    The paper's method 1: chase the predecessor's *current* position keeping a distance gap
    (``max(gap_min_m, v_pred T)``), with the predecessor's speed fed forward.
``default``
    Trajectory tracking (Kanayama-style) of the predecessor's *smoothed* path (a local quadratic
    fit over ±0.4 s of broadcast samples, see :meth:`PoseHistory.smoothed_at`, so that the
    broadcast noise is not passed down the column; the yaw rate fed forward is the smoothed
    path's curvature times the reference speed). The reference is the
    predecessor's pose ``T`` seconds of *moving time* ago (moving time stops while the
    predecessor stands, so the time gap does not collapse into the predecessor when the leader
    stops longer than T, and the follower restarts as soon as its predecessor does). Feed-forward
    of the reference speed and yaw rate, averaged over a window (low-pass without lag, because
    the history already holds the samples after the reference point) and taken
    ``preview_s`` ahead to cancel the actuation lag; feedback on the longitudinal, lateral and
    heading errors with speed-scheduled gains so the lateral error decays like a critically
    damped second-order system of natural frequency ``omega_n_radps`` at any speed. The
    scheduled point sets only the speed (the along-track error is the distance along the path
    to it); the lateral and heading errors and the curvature are taken at the path point
    abreast of the robot (``project``), so a robot held back behind its schedule drives along
    the path instead of cutting the chord to the scheduled point. That abreast point, with the
    robot's own speed, is also the reference it hands down.

What a follower tracks (:attr:`FollowerController.follows`): every law returns its
*reference*, the point of the path it tracked at this tick (:class:`PathPoint`; for
``default`` the point abreast of the robot), which the robot broadcasts with its pose. A
follower whose controller follows ``"path"`` (the ``default`` law's choice) stores its
predecessor's broadcast reference in its history instead of the predecessor's pose, when there
is one: it then tracks the leader's path handed down the column, not the predecessor's own
deviations from it, which otherwise add up robot by robot (each robot's actuation noise and
tracking error would reach every robot behind it). ``"pose"`` (the
``paper`` and ``direct`` laws' choice, as in the paper) stores the poses. The leader broadcasts
no reference, so the first follower tracks the leader's poses either way, and so does a robot
whose predecessor stands or holds. The distance guard always works on the predecessor's real
position.

Pure Python, no numpy, no I/O.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import fields
from typing import Any, ClassVar, NamedTuple

from convoy_runtime.engine.control.guard import Body, GuardLimits, SafetyGuard
from convoy_runtime.engine.control.history import Coverage, PathLookup, PoseHistory, wrap_angle
from convoy_runtime.engine.errors import ConfigError

__all__ = [
    "CONTROLLER_NAMES",
    "DirectLaw",
    "FollowerCommand",
    "FollowerController",
    "FollowerInputs",
    "FollowerLaw",
    "LawOutput",
    "PaperLaw",
    "PathPoint",
    "TrackingLaw",
    "make_controller",
]


# The named tuples built at every tick are built with tuple.__new__ and all their fields in
# order: a named tuple's own constructor is a Python function, which costs about as much again.
_new = tuple.__new__


class FollowerInputs(NamedTuple):
    """What a follower knows about itself at one control tick."""

    x_m: float
    y_m: float
    yaw_rad: float
    """Own pose estimate, in the same world frame as the predecessor's broadcast poses."""
    v_mps: float = 0.0
    omega_radps: float = 0.0
    """Own measured speed and yaw rate (odometry)."""
    gap_m: float | None = None
    """Measured centre-to-centre distance to the robot ahead (relative sensor), or None to
    derive it from the predecessor's newest broadcast pose."""


class PathPoint(NamedTuple):
    """A law's reference at one tick: where on the path it steered the robot to, and the
    speed and yaw rate of that point along the path (units in the field names)."""

    x_m: float
    y_m: float
    yaw_rad: float
    v_mps: float
    omega_radps: float


class LawOutput(NamedTuple):
    """A law's raw command and the reference it steered to."""

    v_mps: float
    omega_radps: float
    coverage: Coverage
    """Where the law's reference time fell in the predecessor's history."""
    reference: PathPoint | None
    """The point tracked (None: the law tracks no point of a path, e.g. ``direct``)."""
    abreast: bool = False
    """``reference`` is the path point abreast of the robot, where the robot is on the path
    whatever its speed, rather than a point it is asked to reach."""


class FollowerCommand(NamedTuple):
    """A guarded wheel command plus why it is what it is."""

    v_mps: float
    omega_radps: float
    gap_limited: bool
    """The distance guard lowered the speed (for the robot ahead or another body)."""
    stale: bool
    """No (recent) predecessor data: the guard commanded a stop."""
    coverage: Coverage
    """Where the law's reference time fell in the predecessor's history."""
    raw_v_mps: float
    raw_omega_radps: float
    """The law's output before the guard."""
    reference: PathPoint | None = None
    """The point of the path the law tracked, what the robot broadcasts as its reference
    for the robot behind it. None for ``direct``, when the guard stopped the robot for stale
    data, when it slowed the robot short of a scheduled point (not of an abreast one), and when
    the robot is not near the point (:class:`FollowerController`)."""


class FollowerLaw(ABC):
    """Base of the follower laws: a pure function of history, own pose and time."""

    name: ClassVar[str] = ""
    follows: ClassVar[str] = "pose"
    """What a controller on this law tracks by default: ``"path"`` or ``"pose"`` (module
    docstring)."""

    def __init__(self, *, delay_s: float) -> None:
        """``delay_s``: the time gap T to the predecessor (s)."""
        if not delay_s > 0.0:
            raise ValueError("delay_s must be > 0")
        self.delay_s = float(delay_s)

    @abstractmethod
    def command(self, history: PoseHistory, own: FollowerInputs, t_s: float) -> LawOutput:
        """The raw command and its reference for time ``t_s`` on the predecessor's time
        line. ``history`` is not empty."""


class PaperLaw(FollowerLaw):
    """The paper's law (4)/(5): proportional pursuit of the predecessor's pose at ``t - T``."""

    name = "paper"

    def __init__(self, *, delay_s: float, k1: float = 1.0, k2: float = 1.0) -> None:
        """``k1`` (1/s) gain on the distance to the reference, ``k2`` (1/s) on its heading."""
        super().__init__(delay_s=delay_s)
        self.k1 = float(k1)
        self.k2 = float(k2)

    def command(self, history: PoseHistory, own: FollowerInputs, t_s: float) -> LawOutput:
        ref = history.at(t_s - self.delay_s)
        yaw = own.yaw_rad
        v = self.k1 * ((ref.x_m - own.x_m) * math.cos(yaw) + (ref.y_m - own.y_m) * math.sin(yaw))
        w = self.k2 * wrap_angle(ref.yaw_rad - yaw)
        point = PathPoint(ref.x_m, ref.y_m, ref.yaw_rad, ref.v_mps, ref.omega_radps)
        return LawOutput(v, w, ref.coverage, point)


class DirectLaw(FollowerLaw):
    """The paper's method 1: steer at the predecessor's current position, keep a gap."""

    name = "direct"

    def __init__(
        self, *, delay_s: float, k1: float = 1.0, k2: float = 2.0, gap_min_m: float = 0.3
    ) -> None:
        """``k1`` (1/s) on the gap error, ``k2`` (1/s) on the bearing; the kept distance is
        ``max(gap_min_m, v_pred * delay_s)`` (m)."""
        super().__init__(delay_s=delay_s)
        self.k1 = float(k1)
        self.k2 = float(k2)
        self.gap_min_m = float(gap_min_m)

    def command(self, history: PoseHistory, own: FollowerInputs, t_s: float) -> LawOutput:
        pred = history.at(t_s)
        dx = pred.x_m - own.x_m
        dy = pred.y_m - own.y_m
        dist = math.hypot(dx, dy)
        bearing = wrap_angle(math.atan2(dy, dx) - own.yaw_rad) if dist > 1e-9 else 0.0
        gap_m = max(self.gap_min_m, abs(pred.v_mps) * self.delay_s)
        v = pred.v_mps * math.cos(bearing) + self.k1 * (dist - gap_m)
        return LawOutput(v, self.k2 * bearing, pred.coverage, None)


class TrackingLaw(FollowerLaw):
    """Tracking of the predecessor's path with moving-time delay, preview feed-forward and
    speed-scheduled lateral feedback (the ``default`` law)."""

    name = "default"
    follows = "path"

    def __init__(
        self,
        *,
        delay_s: float,
        omega_n_radps: float = 2.5,
        zeta: float = 1.0,
        kx_per_s: float = 1.0,
        preview_s: float = 0.1,
        ff_window_s: float = 0.4,
        v_schedule_mps: float = 0.02,
        project: bool = True,
    ) -> None:
        """Create the law.

        Args:
            delay_s: time gap T, counted in the predecessor's moving time (s).
            omega_n_radps: natural frequency of the lateral error dynamics (rad/s).
            zeta: damping ratio of the lateral error dynamics; 1 (critical damping) keeps the
                response to a step of the path free of overshoot.
            kx_per_s: gain on the longitudinal error (1/s).
            preview_s: how far ahead of the reference the feed-forward is read; set it to the
                robot's actuation lag plus one control period (s).
            ff_window_s: width of the centred averaging window of the feed-forward (s).
            v_schedule_mps: below about this reference speed the lateral gain fades out (m/s).
            project: steer to the path point abreast of the robot (True), or to the scheduled
                point itself (False, which cuts corners when the robot runs behind it).
        """
        super().__init__(delay_s=delay_s)
        self.omega_n_radps = float(omega_n_radps)
        self.zeta = float(zeta)
        self.kx_per_s = float(kx_per_s)
        self.preview_s = float(preview_s)
        self.ff_window_s = float(ff_window_s)
        self.v_schedule_mps = float(v_schedule_mps)
        self.project = bool(project)
        self._wn2 = self.omega_n_radps**2
        self._kth = 2.0 * self.zeta * self.omega_n_radps
        self._v0_sq = self.v_schedule_mps**2

    def command(self, history: PoseHistory, own: FollowerInputs, t_s: float) -> LawOutput:
        # This runs at every tick of every follower: the inputs and the reference point are
        # unpacked once, min()/max() are written out (`b if b < a else a` is min(a, b)), and
        # of the feed-forward point only the curvature is read.
        x_own, y_own, yaw, v_own, _, _ = own
        m_ref = history.moving_time_at(t_s) - self.delay_s
        t_ref = history.time_at_moving_time(m_ref)
        ref = history.smoothed_at(t_ref)
        t_ff = history.time_at_moving_time(m_ref + self.preview_s)
        half = 0.5 * self.ff_window_s
        v_r = history.mean_speed(t_ff - half, t_ff + half)
        # The reference point runs through the predecessor's past at (moving rate now) /
        # (moving rate back then) of real time: it halts when the predecessor halts, even
        # though the predecessor was at full speed where the reference stands.
        v_ff = v_r  # unscaled, for the yaw rate fed forward at t_ff (below)
        rate_ref = history.moving_rate(v_r)
        scale = 1.0
        if rate_ref > 0.0:
            scale = history.moving_rate(history.newest_v_mps) / rate_ref
            scale = scale if scale < 1.0 else 1.0
            v_r *= scale
        coverage, ref_x, ref_y, ref_yaw, ref_k = ref
        c = math.cos(yaw)
        s = math.sin(yaw)
        dx = ref_x - x_own
        dy = ref_y - y_own
        ex = c * dx + s * dy
        ey = c * dy - s * dx
        eth = wrap_angle(ref_yaw - yaw)
        abreast = False
        w_r: float | None = None  # the feed-forward yaw rate, where the robot steers to
        if self.project:
            near, s_ref, s_near = self._project(history, x_own, y_own, ref, t_ref)
            ndx = near.x_m - x_own
            ndy = near.y_m - y_own
            if ndx * ndx + ndy * ndy <= dx * dx + dy * dy:
                # Steer to the path where the robot is; the scheduled point sets the speed only.
                abreast = True
                if near is not ref:
                    ex = s_ref - s_near + c * ndx + s * ndy
                    ey = c * ndy - s * ndx
                    eth = wrap_angle(near.yaw_rad - yaw)
                    s_ff = s_near + (0.0 if v_r < 0.0 else v_r) * self.preview_s
                    w_r = history.curvature_at(history.time_at_distance(s_ff)) * v_r
        if w_r is None:
            # Yaw rate fed forward from the smoothed path's curvature, consistent with the
            # path the follower tracks (the broadcast yaw rate carries the predecessor's own
            # corrections); scaled as the speed is.
            w_r = history.curvature_at(t_ff) * v_ff
            if rate_ref > 0.0:
                w_r *= scale
        v = v_r * math.cos(eth) + self.kx_per_s * ex
        w = w_r + self._wn2 * v_r / (v_r * v_r + self._v0_sq) * ey + self._kth * math.sin(eth)
        if abreast:
            # Handed down: where this robot is on the path and how fast it moves along it, so
            # the robot behind keeps its time gap to this robot, not to this robot's schedule.
            point = _new(PathPoint, (near.x_m, near.y_m, near.yaw_rad, v_own,
                                     near.curvature_per_m * v_own))
        else:
            # The reference point's own speed (no preview): what the robot behind reads as
            # this robot's path speed, so its moving time stops where this reference stopped.
            v_pt = history.mean_speed(t_ref - half, t_ref + half) * scale
            point = _new(PathPoint, (ref_x, ref_y, ref_yaw, v_pt, ref_k * v_pt))
        return _new(LawOutput, (v, w, coverage, point, abreast))

    @staticmethod
    def _project(history: PoseHistory, x_m: float, y_m: float, ref: PathLookup,
                 t_ref: float) -> tuple[PathLookup, float, float]:
        """The point of the smoothed path abreast of the robot at ``(x_m, y_m)``, searched
        from the scheduled point ``ref`` (at ``t_ref``) along the distance travelled, with the
        distance travelled at ``ref`` and at that point (m). ``ref`` itself when the robot is
        level with it."""
        s_ref = history.distance_at(t_ref)
        s_p = s_ref
        near = ref
        for _ in range(_PROJECT_STEPS):
            _, near_x, near_y, near_yaw, _ = near
            along = math.cos(near_yaw) * (x_m - near_x) + math.sin(near_yaw) * (y_m - near_y)
            s_next = s_p + along
            if abs(s_next - s_p) < _PROJECT_TOL_M:
                break
            s_p = s_next
            near = history.smoothed_at(history.time_at_distance(s_p))
        return near, s_ref, s_p


_LAWS: dict[str, type[FollowerLaw]] = {
    PaperLaw.name: PaperLaw,
    DirectLaw.name: DirectLaw,
    TrackingLaw.name: TrackingLaw,
}
CONTROLLER_NAMES: tuple[str, ...] = tuple(_LAWS)
"""Names :func:`make_controller` accepts."""


class FollowerController:
    """A follower law under the distance guard, owning the predecessor's history.

    The agent feeds every predecessor sample to :meth:`add` (stamps on the predecessor's clock),
    which stores the pose or the reference it carries in :attr:`history` as :attr:`follows`
    says, and calls :meth:`step` at its control rate with its own pose estimate and its current
    time mapped onto the predecessor's time line.
    """

    __slots__ = ("_pred", "follows", "guard", "history", "law", "reference_tolerance_m")

    def __init__(self, law: FollowerLaw, guard: SafetyGuard, history: PoseHistory, *,
                 follows: str | None = None, reference_tolerance_m: float = 0.1) -> None:
        """Create the controller.

        Args:
            law, guard, history: its parts.
            follows: ``"path"`` or ``"pose"`` (None: the law's choice,
                :attr:`FollowerLaw.follows`).
            reference_tolerance_m: a step's :attr:`FollowerCommand.reference` is withheld
                (None) when the robot stands farther than this from it (m): a robot held back
                (by the guard, a lowered speed, a manoeuvre) hands its own pose down the column,
                not a path it is not on.
        """
        follows = law.follows if follows is None else follows
        if follows not in _FOLLOWS:
            raise ValueError(f"follows must be one of {list(_FOLLOWS)}, not {follows!r}")
        if not reference_tolerance_m > 0.0:
            raise ValueError("reference_tolerance_m must be > 0")
        self.law = law
        self.guard = guard
        self.history = history
        self.follows = follows
        self.reference_tolerance_m = float(reference_tolerance_m)
        self._pred: tuple[float, float, float, float, float] | None = None

    def add(self, t_s: float, x_m: float, y_m: float, yaw_rad: float, v_mps: float = 0.0,
            omega_radps: float = 0.0, reference: PathPoint | None = None,
            reference_t_s: float | None = None) -> bool:
        """Store one predecessor sample: its pose at ``t_s`` and the reference it broadcast,
        if any, which is for ``reference_t_s`` (default ``t_s``). Into :attr:`history` goes the
        reference when this controller follows ``"path"`` and there is one, else the pose.
        Returns False when the history dropped the sample (duplicate, too old or not finite)."""
        newest = self._pred
        if newest is None or t_s >= newest[0]:
            self._pred = (t_s, x_m, y_m, yaw_rad, v_mps)
        if reference is not None and self.follows == "path":
            return self.history.add(t_s if reference_t_s is None else reference_t_s, *reference)
        return self.history.add(t_s, x_m, y_m, yaw_rad, v_mps, omega_radps)

    def near(self, reference: PathPoint | None, x_m: float, y_m: float) -> PathPoint | None:
        """``reference`` if the robot at ``(x_m, y_m)`` stands within
        :attr:`reference_tolerance_m` of it, else None. :meth:`step` checks the pose it was
        given; a caller that shifted that pose (a manoeuvre's lateral offset) checks the
        robot's own pose again with this."""
        if reference is None or math.hypot(reference.x_m - x_m, reference.y_m - y_m) > (
                self.reference_tolerance_m):
            return None
        return reference

    def _predecessor_xy(self, t_s: float) -> tuple[float, float]:
        """The predecessor's position at ``t_s``: its newest pose given to :meth:`add`,
        extrapolated at its speed as the history would, else the history's sample."""
        newest = self._pred
        if newest is None:
            pred = self.history.at(t_s)
            return pred.x_m, pred.y_m
        t0, x, y, yaw, v = newest
        # min(max(t_s - t0, 0.0), max_extrapolation_s), written out (every tick).
        dt = t_s - t0
        dt = 0.0 if dt < 0.0 else dt
        ext_s = self.history.max_extrapolation_s
        ds = v * (ext_s if ext_s < dt else dt)
        return x + ds * math.cos(yaw), y + ds * math.sin(yaw)

    @property
    def newest_sample(self) -> tuple[float, float, float, float, float] | None:
        """The predecessor's newest sample given to :meth:`add`: ``(t_s, x_m, y_m, yaw_rad,
        v_mps)`` (its pose, whatever the history stores); None before the first."""
        return self._pred

    @property
    def name(self) -> str:
        """The law's registry name."""
        return self.law.name

    def step(self, inputs: FollowerInputs, t_s: float, *, bodies: Sequence[Body] = (),
             pose: tuple[float, float, float] | None = None) -> FollowerCommand:
        """One control tick.

        Args:
            inputs: own pose estimate and speeds, optional measured gap.
            t_s: now, on the predecessor's time line (s).
            bodies: every other robot this robot knows of (the predecessor too), for the
                guard's collision check along the predicted arc (:mod:`.guard`).
            pose: the robot's own ``(x_m, y_m, yaw_rad)`` for that check, when ``inputs``
                carries a shifted pose (a manoeuvre's lateral offset); default ``inputs``'.

        Returns:
            The guarded command. With no predecessor sample yet the command is a stop (stale).
        """
        history = self.history
        newest_t_s = history.newest_t_s
        if newest_t_s is None:
            out = self.guard.apply(0.0, 0.0, t_s=t_s, gap_m=None, data_age_s=math.inf)
            return FollowerCommand(out.v_mps, 0.0, gap_limited=out.gap_limited, stale=True,
                                   coverage=Coverage.EMPTY, raw_v_mps=0.0, raw_omega_radps=0.0)
        v_raw, w_raw, coverage, reference, abreast = self.law.command(history, inputs, t_s)
        x, y, yaw, _, _, gap_m = inputs
        if gap_m is None:
            px, py = self._predecessor_xy(t_s)
            dx = px - x
            dy = py - y
            # Only a robot in front limits forward speed.
            if dx * math.cos(yaw) + dy * math.sin(yaw) > 0.0:
                gap_m = math.hypot(dx, dy)
        if bodies and pose is None:
            pose = (x, y, yaw)
        v, w, gap_limited, stale, body_limited = self.guard.apply(
            v_raw, w_raw, t_s=t_s, gap_m=gap_m, data_age_s=t_s - newest_t_s, pose=pose,
            bodies=bodies,
        )
        held = gap_limited or body_limited
        if stale or (held and not abreast):
            # A point the robot was asked to reach but is held back from is not its path.
            reference = None
        return _new(FollowerCommand, (v, w, held, stale, coverage, v_raw, w_raw,
                                      self.near(reference, x, y)))


_FOLLOWS = ("path", "pose")
# The default law's search for the path point abreast of the robot: Newton steps along the
# distance travelled, which converge in one or two while the robot is much closer to the path
# than the path's radius of curvature.
_PROJECT_STEPS = 3
_PROJECT_TOL_M = 1e-4


# The default law tracks the predecessor's path smoothed over ±0.4 s (8 samples either side at
# the agent's 20 Hz: the broadcast noise shrinks about 2x, 3x at 50 Hz). The window must end
# well before the reference, T behind the newest sample, hence at most 0.4 T; much wider
# windows cut curvature steps measurably.
_SMOOTH_HALF_WINDOW_S = 0.4
_HISTORY_KEYS = (
    "max_duration_s",
    "max_samples",
    "max_extrapolation_s",
    "moving_speed_mps",
    "smooth_half_window_s",
)
_GUARD_KEYS = tuple(f.name for f in fields(GuardLimits))
_CONTROLLER_KEYS = ("follows", "reference_tolerance_m")


def _law_keys(cls: type[FollowerLaw]) -> tuple[str, ...]:
    code = cls.__init__.__code__
    return code.co_varnames[1 : code.co_argcount + code.co_kwonlyargcount]


def make_controller(name: str, **params: Any) -> FollowerController:
    """Build a guarded follower controller by law name.

    Args:
        name: one of :data:`CONTROLLER_NAMES` (``paper``, ``direct``, ``default``).
        **params: the law's parameters (``delay_s`` is required; ``k1``, ``k2`` for ``paper``;
            see each law), the guard's :class:`GuardLimits` fields (``safety_distance_m``,
            ``v_max_mps``, ``omega_max_radps``, ``a_max_mps2``, ``alpha_max_radps2``,
            ``allow_reverse``, ...), and the history's (``max_duration_s``, ``max_samples``,
            ``max_extrapolation_s``, ``moving_speed_mps``), and ``follows`` (``"path"`` or
            ``"pose"``) and ``reference_tolerance_m`` (:class:`FollowerController`). A
            ``None`` value means "default".

    Raises:
        ConfigError: unknown name, unknown parameter (named) or invalid value.
    """
    cls = _LAWS.get(name)
    if cls is None:
        raise ConfigError(f"unknown controller {name!r}; expected one of {list(CONTROLLER_NAMES)}")
    law_keys = _law_keys(cls)
    law_p: dict[str, Any] = {}
    guard_p: dict[str, Any] = {}
    hist_p: dict[str, Any] = {}
    ctrl_p: dict[str, Any] = {}
    for key, value in params.items():
        if value is None:
            continue
        if key in _CONTROLLER_KEYS:
            ctrl_p[key] = value
        elif key in law_keys:
            law_p[key] = value
        elif key in _GUARD_KEYS:
            guard_p[key] = value
        elif key in _HISTORY_KEYS:
            hist_p[key] = value
        else:
            raise ConfigError(
                f"controller {name!r}: unknown parameter {key!r}; accepted: "
                f"{sorted((*law_keys, *_GUARD_KEYS, *_HISTORY_KEYS, *_CONTROLLER_KEYS))}"
            )
    if "delay_s" not in law_p:
        raise ConfigError(f"controller {name!r}: parameter 'delay_s' is required")
    try:
        law = cls(**law_p)
        guard = SafetyGuard(GuardLimits(**guard_p))
        delay_s = float(law_p["delay_s"])
        hist_p.setdefault("max_duration_s", 3.0 * delay_s + 30.0)
        hist_p.setdefault("max_samples", 8192)
        if cls is TrackingLaw:
            hist_p.setdefault("smooth_half_window_s", min(_SMOOTH_HALF_WINDOW_S, 0.4 * delay_s))
        history = PoseHistory(**hist_p)
        return FollowerController(law, guard, history, **ctrl_p)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"controller {name!r}: {exc}") from exc
