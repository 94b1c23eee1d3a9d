"""The distance guard and saturation every follower command passes through.

Whatever law produced a command, the same guard bounds it: forward speed limited so that the
robot can always stop before it comes closer than the safety distance to the robot ahead and
to every other robot body it knows of, no reverse motion unless configured, speed / yaw-rate
and acceleration limits, and a stop when the predecessor's data goes stale. Pure Python, no
I/O: the robot agent and the lockstep harnesses use this one class.

The collision guard against every body (:meth:`SafetyGuard.max_speed_for_bodies`):

=========================  =================================================================
what counts                every :class:`Body` given (all robots of the fleet the caller
                           knows of, any column, standing or moving), at its broadcast pose
                           moved on along its broadcast (v, ω) by its age, at most
                           ``body_extrapolation_s``; bodies older than ``body_max_age_s``
                           are left out
along what                 the robot's own predicted arc: the constant-curvature arc of the
                           (v, ω) the law asks for, after saturation
limit                      half the stop margin before the first arc length at which the
                           centre would come closer to a body's centre than the safety
                           distance plus half the margin (or than now, if closer already);
                           the speed is what stops the robot there (the same ramp as the
                           gap to the robot ahead): head on, it stops at the safety distance
                           plus the margin; an arc passing a body at half the margin or
                           more is not limited
never limited              motion that keeps or opens the distance to every body (a robot
                           already too close may always move apart), and turning in place
                           (the centre does not move)
moving bodies              one that would meet the robot ahead within ``body_lookahead_s``
                           (both at constant velocity): the points it passes over that time
                           count as standing bodies, so a robot crossing or coming the other
                           way is yielded to before it reaches the arc
right of way               a body ahead on the right headed across the robot's way, moving
                           or not: the points of its straight way ahead count too, so two
                           robots meeting at a crossing never both creep in and lock
=========================  =================================================================

Only what lies on the forward arc counts, so a robot is never held by a body beside or behind
it, and two robots facing each other can each turn away and leave. A speed the bodies lower
keeps the law's curvature, so the robot drives the arc that was checked, more slowly.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

__all__ = ["Body", "GuardLimits", "GuardOutput", "SafetyGuard"]

# Within this much of its stopping point a robot held by the gap stops instead of creeping up
# on it at gap_gain_per_s × the free distance, which never quite ends and which each robot
# behind a creeping one would add to.
_CREEP_M = 0.005
# Too close already, a robot may still drive an arc that brings it at most this much closer
# to the body (m): abreast of it, rounding and noise must not hold the robot.
_APPROACH_M = 1e-3
# At most this many points of a body's path are checked (a long path's are then farther apart
# than a quarter of the safety distance plus margin).
_SWEEP_POINTS = 32
# A body's heading crosses this robot's way when it points at least 15° across it.
_CROSSING_SIN = math.sin(math.radians(15.0))
# A body slower than this is taken as standing (m/s): no path of its own is checked.
_MOVING_MPS = 0.01
# Below this |curvature| (1/m) the predicted arc is taken as a straight line.
_STRAIGHT_PER_M = 1e-6
# Distances are compared against the horizon with this much to spare for rounding (m).
_ROUNDING_M = 1e-6
# The named tuples built at every tick are built with tuple.__new__ and all their fields in
# order: a named tuple's own constructor is a Python function, which costs about as much again.
_new = tuple.__new__


class Body(NamedTuple):
    """Another robot as the guard sees it: its newest broadcast pose and motion, and how old
    that pose is (units in the names)."""

    x_m: float
    y_m: float
    yaw_rad: float = 0.0
    v_mps: float = 0.0
    omega_radps: float = 0.0
    age_s: float = 0.0


@dataclass(frozen=True, slots=True, kw_only=True)
class GuardLimits:
    """Robot limits and safety numbers the guard enforces (units in the names)."""

    safety_distance_m: float = 0.15
    """Centre-to-centre distance to the robot ahead, and to every body, never undercut."""
    stop_margin_m: float = 0.03
    """Extra distance the guard aims to stop short of the safety distance by."""
    gap_gain_per_s: float = 1.5
    """Near the stopping point speed is at most this times the free distance (1/s)."""
    v_max_mps: float = 0.3
    omega_max_radps: float = 2.0
    a_max_mps2: float = 0.5
    """Longitudinal acceleration and braking limit."""
    alpha_max_radps2: float = 4.0
    """Yaw acceleration limit."""
    allow_reverse: bool = False
    keep_curvature: bool = True
    """Driving forward, a yaw rate over its limit lowers the speed by the same factor, so the
    robot turns as tightly as the law asked, more slowly, instead of running wide. (A speed
    over its limit leaves the yaw rate alone: the law's speed includes its catching up, and
    scaling the yaw rate down with it would widen the turn.)"""
    stale_after_s: float = 1.5
    """Predecessor data older than this stops the follower."""
    body_guard: bool = True
    """Limit the speed for every :class:`Body` on the predicted arc (False: only the gap to
    the robot ahead limits it)."""
    body_extrapolation_s: float = 0.5
    """A body's pose is moved on along its broadcast motion by its age, at most this long (s):
    an agent that falls silent has its board stop it within the SET_WHEELS ttl."""
    body_lookahead_s: float = 2.0
    """A moving body is yielded to when, both moving on at constant velocity, it would come
    within the safety distance plus margin ahead of the robot this soon (s); its path over
    this long then counts as occupied."""
    body_max_age_s: float = 30.0
    """Bodies whose pose is older than this are left out (s). A robot that stops
    broadcasting stands where its board stopped it, so its last pose stays an obstacle for
    this long; a robot powered down and carried away no longer blocks the path after it."""

    def __post_init__(self) -> None:
        if self.safety_distance_m < 0.0 or self.stop_margin_m < 0.0:
            raise ValueError("safety_distance_m and stop_margin_m must be >= 0")
        if self.body_extrapolation_s < 0.0:
            raise ValueError("body_extrapolation_s must be >= 0")
        for name in ("gap_gain_per_s", "v_max_mps", "omega_max_radps", "a_max_mps2",
                     "alpha_max_radps2", "stale_after_s", "body_max_age_s",
                     "body_lookahead_s"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0")


class GuardOutput(NamedTuple):
    """A command after the guard."""

    v_mps: float
    omega_radps: float
    gap_limited: bool
    """True when the distance to the robot ahead lowered the speed."""
    stale: bool
    """True when the predecessor's data was too old and the guard commanded a stop."""
    body_limited: bool = False
    """True when a body on the predicted arc lowered the speed (below the gap's limit)."""


class SafetyGuard:
    """Distance guard plus saturation with acceleration limits; stateful (last command)."""

    __slots__ = ("_arc", "_horizon_m", "_last_t_s", "_last_v", "_last_w", "limits")

    def __init__(self, limits: GuardLimits | None = None) -> None:
        """Create a guard. ``limits`` defaults to :class:`GuardLimits` defaults."""
        self.limits = limits if limits is not None else GuardLimits()
        lim = self.limits
        # Arc length beyond which no body lowers the speed below v_max: the free distance
        # from which the gap ramp allows full speed, plus the margin.
        v = lim.v_max_mps
        self._horizon_m = (max(v * v / (2.0 * lim.a_max_mps2), v / lim.gap_gain_per_s)
                           + lim.stop_margin_m + _CREEP_M)
        safety = lim.safety_distance_m
        margin = lim.stop_margin_m
        # Bodies that pass beside the arc within the stop margin count too: poses carry noise.
        keep = safety + margin
        # Inside the margin an arc may still pass a body at half the margin or more.
        floor = safety + 0.5 * margin
        reach = self._horizon_m + keep
        # Past this distance of the robot (plus a rounding margin) a point lies beyond the
        # horizon for every arc.
        far = reach + _ROUNDING_M
        # What arc_clearance_m needs of the limits, computed once (it runs for every body of
        # the fleet at every tick: one tuple to unpack instead of attribute reads).
        self._arc = (floor, floor * floor, keep - floor, reach, keep * keep, reach * reach,
                     far * far, lim.body_lookahead_s, lim.body_max_age_s,
                     lim.body_extrapolation_s, self._horizon_m)
        self.reset()

    def reset(self, *, v_mps: float = 0.0, omega_radps: float = 0.0) -> None:
        """Forget the time of the last command and set the command the rate limits start from."""
        self._last_t_s: float | None = None
        self._last_v = v_mps
        self._last_w = omega_radps

    def max_speed_for_gap(self, gap_m: float) -> float:
        """Highest forward speed (m/s) from which the robot still stops outside the safety
        distance, given the centre-to-centre distance ``gap_m`` to the robot ahead."""
        lim = self.limits
        free = gap_m - lim.safety_distance_m - lim.stop_margin_m
        if free <= _CREEP_M:
            return 0.0
        # min() written out (every command): the ramp's lower part.
        v_stop = math.sqrt(2.0 * lim.a_max_mps2 * free)
        v_ramp = lim.gap_gain_per_s * free
        return v_ramp if v_ramp < v_stop else v_stop

    def arc_clearance_m(self, x_m: float, y_m: float, yaw_rad: float, v_mps: float,
                        omega_radps: float, bodies: Iterable[Body]) -> float:
        """Arc length (m) the robot at ``(x_m, y_m, yaw_rad)`` may still drive forward along
        the arc of ``(v_mps, omega_radps)`` before it must stand, for the bodies near that
        arc; ``inf`` when none within the guard's horizon lies on it.

        For each body (taken where it is now: its pose moved on by its age, at most
        :attr:`GuardLimits.body_extrapolation_s`), with ``d`` the present centre distance,
        ``D`` the safety distance and ``m`` the stop margin:

        * ``d >= D + m/2``: the arc length until the centre comes within ``D + m/2``, less
          ``m/2``: head on, the robot stops at ``D + m``, and an arc that passes the body at
          ``D + m/2`` or more goes on at any speed (a robot beside a body is not held);
        * ``d < D + m/2`` (too close already): the arc length until it comes closer than now
          (less 1 mm), less ``m/2``: only motion apart goes on;
        * a body that moves and would meet the robot (both moving on at constant velocity,
          the two would come within ``D + m`` of each other ahead of the robot within
          :attr:`GuardLimits.body_lookahead_s`): also every point the body passes over the
          look-ahead, taken as a standing body, so a robot crossing or coming the other way
          is yielded to before it reaches the arc;
        * a body ahead on the right, headed across the robot's way (by 15° or more), moving
          or not: also every point of its straight way ahead, up to the guard's horizon past
          the robot; it has right of way, so two robots meeting at a crossing never both
          creep in and lock each other.
        """
        (floor, floor2, less, reach, keep2, reach2, far2, look_s, max_age_s, ext_s,
         horizon) = self._arc
        c = math.cos(yaw_rad)
        s = math.sin(yaw_rad)
        k = omega_radps / v_mps if v_mps > 1e-9 else 0.0
        vx = v_mps * c
        vy = v_mps * s
        straight = abs(k) < _STRAIGHT_PER_M
        rho = 0.0 if straight else 1.0 / k
        best = math.inf
        inf = math.inf
        sqrt = math.sqrt
        sin = math.sin
        forward = v_mps > 0.0
        # This loop runs for every body of the fleet at every tick (O(N²) over a column), and
        # most bodies are far: each test below is ordered so that a far body costs as few
        # operations as possible (the lateral coordinate b only for a body ahead or near).
        for bx, by, byaw, bv, bw, age in bodies:
            if not age <= max_age_s:
                continue
            if age > 0.0 and bv != 0.0:
                bx, by = _advance(bx, by, byaw, bv, bw, age if age < ext_s else ext_s)
            dx = bx - x_m
            dy = by - y_m
            d2 = dx * dx + dy * dy
            if not d2 < inf:
                continue  # a pose that is not finite is no body (the models reject them)
            near = d2 <= reach2
            # The body in this robot's frame: a ahead, b to the left.
            a = c * dx + s * dy
            if d2 >= keep2:
                vb = bv if bv >= 0.0 else -bv
                if forward and vb > _MOVING_MPS and (near or sqrt(d2) - reach < vb * look_s):
                    # Relative motion at constant velocities: would the two come within D + m
                    # of each other ahead of this robot within the look-ahead? Then the body's
                    # own path over the look-ahead counts as occupied, so the robot stops
                    # short of where it is going to pass. (A body farther than the horizon
                    # plus that path cannot reach the arc.)
                    wx = bv * math.cos(byaw) - vx
                    wy = bv * sin(byaw) - vy
                    pw = dx * wx + dy * wy
                    if pw < 0.0:
                        ww = wx * wx + wy * wy
                        disc = pw * pw - ww * (d2 - keep2)
                        if disc > 0.0:
                            tc = (-pw - sqrt(disc)) / ww
                            if tc <= look_s and c * (dx + wx * tc) + s * (dy + wy * tc) > 0.0:
                                swept = self._path_hit(bx, by, byaw, bv, bw, look_s, x_m, y_m,
                                                       c, s, straight, rho)
                                if swept < best:
                                    best = swept
                if a > 0.0 and c * dy - s * dx < 0.0 and sin(byaw - yaw_rad) > _CROSSING_SIN:
                    # Right of way: a body ahead on the right, headed across this robot's
                    # way, goes first, moving or not; its straight way ahead (up to the
                    # horizon past this robot) counts as occupied, so two robots meeting at a
                    # crossing never both creep in and lock.
                    length = sqrt(d2) + reach
                    cb = math.cos(byaw)
                    sb = sin(byaw)
                    # No point of that way comes nearer than its segment's distance to the
                    # robot, and no arc reaches within D + m of a point sooner than its
                    # distance less D + m: a way that passes farther than the horizon plus
                    # D + m cannot count.
                    along = -(dx * cb + dy * sb)
                    along = 0.0 if along < 0.0 else (length if along > length else along)
                    ox = dx + along * cb
                    oy = dy + along * sb
                    if ox * ox + oy * oy < far2:
                        ray = self._path_hit(bx, by, byaw, 1.0, 0.0, length, x_m, y_m, c, s,
                                             straight, rho)
                        if ray < best:
                            best = ray
            if not near:
                continue
            b = c * dy - s * dx
            # Stop half the margin (along the arc) short of D + m/2 from the body, or of the
            # present distance when closer than that already.
            if d2 >= floor2:
                r = floor
            else:
                r = sqrt(d2) - _APPROACH_M
                if r <= 0.0:
                    continue
            if straight:
                q = r * r - b * b
                if q <= 0.0:
                    continue
                root = sqrt(q)
                if a + root <= 0.0:
                    continue
                hit = max(0.0, a - root)
            else:
                hit = _circle_hit(a, b, rho, r)
            free = hit - less
            if free < best:
                best = free
        return best if best < horizon else math.inf

    def _path_hit(self, bx: float, by: float, yaw_b: float, v_mps: float, omega_radps: float,
                  duration_s: float, x_m: float, y_m: float, c: float, s: float,
                  straight: bool, rho: float) -> float:
        """The free arc length for the points of the path a body at ``(bx, by, yaw_b)``
        drives in ``duration_s`` at ``(v_mps, omega_radps)``, each taken as a standing body
        (the rule of :meth:`arc_clearance_m` outside ``D + m/2``), sampled every quarter of
        ``D + m`` (at most ``_SWEEP_POINTS`` points). A point already within ``D + m/2`` of
        the robot holds it if the robot heads towards it."""
        lim = self.limits
        floor = lim.safety_distance_m + 0.5 * lim.stop_margin_m
        less = 0.5 * lim.stop_margin_m
        span = abs(v_mps) * duration_s
        step = 0.25 * (lim.safety_distance_m + lim.stop_margin_m)
        n = min(_SWEEP_POINTS, max(1, math.ceil(span / step))) if step > 0.0 else 1
        floor2 = floor * floor
        best = math.inf
        for j in range(1, n + 1):
            qx, qy = _advance(bx, by, yaw_b, v_mps, omega_radps, duration_s * j / n)
            dx = qx - x_m
            dy = qy - y_m
            a = c * dx + s * dy
            if dx * dx + dy * dy < floor2:
                if a > _APPROACH_M:
                    return 0.0
                continue
            b = c * dy - s * dx
            if straight:
                q = floor2 - b * b
                if q <= 0.0 or a + math.sqrt(q) <= 0.0:
                    continue
                hit = max(0.0, a - math.sqrt(q))
            else:
                hit = _circle_hit(a, b, rho, floor)
            if hit - less < best:
                best = hit - less
        return best

    def max_speed_for_bodies(self, x_m: float, y_m: float, yaw_rad: float, v_mps: float,
                             omega_radps: float, bodies: Iterable[Body]) -> float:
        """Highest forward speed (m/s) from which the robot, driving the arc of ``(v_mps,
        omega_radps)``, still stops within :meth:`arc_clearance_m` (the same ramp as
        :meth:`max_speed_for_gap`); ``inf`` when no body lies on that arc."""
        free = self.arc_clearance_m(x_m, y_m, yaw_rad, v_mps, omega_radps, bodies)
        if free == math.inf:
            return math.inf
        lim = self.limits
        return self.max_speed_for_gap(free + lim.safety_distance_m + lim.stop_margin_m)

    def apply(
        self,
        v_mps: float,
        omega_radps: float,
        *,
        t_s: float,
        gap_m: float | None,
        data_age_s: float = 0.0,
        pose: tuple[float, float, float] | None = None,
        bodies: Sequence[Body] = (),
    ) -> GuardOutput:
        """Bound one command.

        Args:
            v_mps, omega_radps: the law's command.
            t_s: time of this command (s, any monotonic time line); sets the rate-limit step.
            gap_m: centre-to-centre distance to the robot ahead (m) when it is in front of
                this robot; None when unknown or not in front (no distance limit applies).
            data_age_s: age of the newest predecessor sample (s).
            pose: this robot's ``(x_m, y_m, yaw_rad)``, in the bodies' frame; with it, the
                speed is also limited for every body on the predicted arc (module docstring).
            bodies: the other robots (their pose ages on this command's time line).
        """
        lim = self.limits
        # This runs for every command of every follower, so min() and max() are written out:
        # `b if b < a else a` is min(a, b) and `b if b > a else a` is max(a, b), NaN and
        # signed zeros alike, without the cost of a call.
        last_t = self._last_t_s
        if last_t is None:
            dt = 0.0
        else:
            dt = t_s - last_t
            dt = 0.0 if dt < 0.0 else dt
            dt = 0.5 if dt > 0.5 else dt
        self._last_t_s = t_s
        stale = data_age_s > lim.stale_after_s or not (
            math.isfinite(v_mps) and math.isfinite(omega_radps)
        )
        if stale:
            v_mps = 0.0
            omega_radps = 0.0
        v_hi = lim.v_max_mps
        w_hi = lim.omega_max_radps
        v_lo = -v_hi if lim.allow_reverse else 0.0
        v = v_lo if v_lo > v_mps else v_mps
        v = v_hi if v_hi < v else v
        w = -w_hi if -w_hi > omega_radps else omega_radps
        w = w_hi if w_hi < w else w
        if lim.keep_curvature and v > 0.0 and w != omega_radps:
            v *= w_hi / abs(omega_radps)
        gap_limited = False
        if gap_m is not None:
            v_gap = self.max_speed_for_gap(gap_m)
            if v > v_gap:
                v = v_gap
                gap_limited = True
        body_limited = False
        if pose is not None and bodies and lim.body_guard and v > 0.0:
            # max_speed_for_bodies, one call less.
            free = self.arc_clearance_m(pose[0], pose[1], pose[2], v, w, bodies)
            v_body = math.inf if free == math.inf else self.max_speed_for_gap(
                free + lim.safety_distance_m + lim.stop_margin_m)
            if v > v_body:
                # Keep the curvature checked: the robot drives that arc, more slowly. Held to
                # a stand, it may turn in place (its centre stays) and so aim at a free arc.
                if v_body > 0.0:
                    w *= v_body / v
                v = v_body
                body_limited = True
        if dt > 0.0:
            dv = lim.a_max_mps2 * dt
            dw = lim.alpha_max_radps2 * dt
            last_v = self._last_v
            last_w = self._last_w
            v_hi = last_v + dv
            v_low = last_v - dv
            if gap_limited or body_limited:
                # Braking for the robot ahead may use twice the nominal deceleration: the gap
                # limit already assumes nominal braking, the extra covers the command lag.
                v_low = last_v - 2.0 * dv
            v = v_low if v_low > v else v
            v = v_hi if v_hi < v else v
            if not lim.allow_reverse and v < 0.0:
                v = 0.0
            w_low = last_w - dw
            w_hi = last_w + dw
            w = w_low if w_low > w else w
            w = w_hi if w_hi < w else w
        self._last_v = v
        self._last_w = w
        return _new(GuardOutput, (v, w, gap_limited, stale, body_limited))


def _advance(x_m: float, y_m: float, yaw_rad: float, v_mps: float, omega_radps: float,
             dt_s: float) -> tuple[float, float]:
    """Position after ``dt_s`` on the arc of constant ``(v_mps, omega_radps)`` (m)."""
    dth = omega_radps * dt_s
    if abs(dth) < 1e-9:
        return x_m + v_mps * dt_s * math.cos(yaw_rad), y_m + v_mps * dt_s * math.sin(yaw_rad)
    radius = v_mps / omega_radps
    return (x_m + radius * (math.sin(yaw_rad + dth) - math.sin(yaw_rad)),
            y_m - radius * (math.cos(yaw_rad + dth) - math.cos(yaw_rad)))


def _circle_hit(a_m: float, b_m: float, rho_m: float, r_m: float) -> float:
    """First arc length (m) at which a point driving the circle of signed radius ``rho_m``
    (centre ``(0, rho_m)``, starting at the origin heading +x) comes within ``r_m`` of the
    point ``(a_m, b_m)``; ``inf`` when it never does, 0 when it starts within it."""
    ey = b_m - rho_m
    dist_c = math.hypot(a_m, ey)
    arad = abs(rho_m)
    if dist_c < 1e-12:
        return math.inf if arad >= r_m else 0.0
    # On the circle the squared distance is rho² + L² - 2|rho|L cos(Δ): within r_m while
    # cos(Δ) > cos_lim, Δ the angle round the centre from the robot to the body.
    cos_lim = (arad * arad + dist_c * dist_c - r_m * r_m) / (2.0 * arad * dist_c)
    if cos_lim >= 1.0:
        return math.inf
    if cos_lim <= -1.0:
        return 0.0
    half = math.acos(cos_lim)
    # Polar angles round the centre: the robot's start (0, 0) and the body.
    start = math.atan2(-rho_m, 0.0)
    ang = math.atan2(ey, a_m)
    delta = (ang - start) if rho_m > 0.0 else (start - ang)
    delta %= _TWO_PI
    if delta - half <= 0.0 or delta + half >= _TWO_PI:
        return 0.0
    return (delta - half) * arad


_TWO_PI = 2.0 * math.pi
