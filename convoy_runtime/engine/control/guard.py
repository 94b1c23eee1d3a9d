"""The distance guard and saturation every follower command passes through.

Whatever law produced a command, the same guard bounds it: forward speed limited so that the
robot can always stop before it comes closer than the safety distance to the robot ahead,
no reverse motion unless configured, speed / yaw-rate and acceleration limits, and a stop when
the predecessor's data goes stale. Pure Python, no I/O: the robot agent and the lockstep
benchmark use this one class.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

__all__ = ["GuardLimits", "GuardOutput", "SafetyGuard"]

# Within this much of its stopping point a robot held by the gap stops instead of creeping up
# on it at gap_gain_per_s × the free distance, which never quite ends and which each robot
# behind a creeping one would add to.
_CREEP_M = 0.005


@dataclass(frozen=True, slots=True, kw_only=True)
class GuardLimits:
    """Robot limits and safety numbers the guard enforces (units in the names)."""

    safety_distance_m: float = 0.15
    """Centre-to-centre distance to the robot ahead that is never undercut."""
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

    def __post_init__(self) -> None:
        if self.safety_distance_m < 0.0 or self.stop_margin_m < 0.0:
            raise ValueError("safety_distance_m and stop_margin_m must be >= 0")
        for name in ("gap_gain_per_s", "v_max_mps", "omega_max_radps", "a_max_mps2",
                     "alpha_max_radps2", "stale_after_s"):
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


class SafetyGuard:
    """Distance guard plus saturation with acceleration limits; stateful (last command)."""

    __slots__ = ("_last_t_s", "_last_v", "_last_w", "limits")

    def __init__(self, limits: GuardLimits | None = None) -> None:
        """Create a guard. ``limits`` defaults to :class:`GuardLimits` defaults."""
        self.limits = limits if limits is not None else GuardLimits()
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
        return min(math.sqrt(2.0 * lim.a_max_mps2 * free), lim.gap_gain_per_s * free)

    def apply(
        self,
        v_mps: float,
        omega_radps: float,
        *,
        t_s: float,
        gap_m: float | None,
        data_age_s: float = 0.0,
    ) -> GuardOutput:
        """Bound one command.

        Args:
            v_mps, omega_radps: the law's command.
            t_s: time of this command (s, any monotonic time line); sets the rate-limit step.
            gap_m: centre-to-centre distance to the robot ahead (m) when it is in front of
                this robot; None when unknown or not in front (no distance limit applies).
            data_age_s: age of the newest predecessor sample (s).
        """
        lim = self.limits
        dt = 0.0 if self._last_t_s is None else min(max(t_s - self._last_t_s, 0.0), 0.5)
        self._last_t_s = t_s
        stale = data_age_s > lim.stale_after_s or not (
            math.isfinite(v_mps) and math.isfinite(omega_radps)
        )
        if stale:
            v_mps = 0.0
            omega_radps = 0.0
        v_lo = -lim.v_max_mps if lim.allow_reverse else 0.0
        v = min(max(v_mps, v_lo), lim.v_max_mps)
        w = min(max(omega_radps, -lim.omega_max_radps), lim.omega_max_radps)
        if lim.keep_curvature and v > 0.0 and w != omega_radps:
            v *= lim.omega_max_radps / abs(omega_radps)
        gap_limited = False
        if gap_m is not None:
            v_gap = self.max_speed_for_gap(gap_m)
            if v > v_gap:
                v = v_gap
                gap_limited = True
        if dt > 0.0:
            dv = lim.a_max_mps2 * dt
            dw = lim.alpha_max_radps2 * dt
            v_hi = self._last_v + dv
            v_low = self._last_v - dv
            if gap_limited:
                # Braking for the robot ahead may use twice the nominal deceleration: the gap
                # limit already assumes nominal braking, the extra covers the command lag.
                v_low = self._last_v - 2.0 * dv
            v = min(max(v, v_low), v_hi)
            if not lim.allow_reverse and v < 0.0:
                v = 0.0
            w = min(max(w, self._last_w - dw), self._last_w + dw)
        self._last_v = v
        self._last_w = w
        return GuardOutput(v, w, gap_limited, stale)
