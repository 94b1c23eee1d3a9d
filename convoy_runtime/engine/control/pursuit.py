"""The leader's path tracker: pure pursuit along the offboard planner's path.

Pure: no clock, no I/O, no numpy. The leader's agent (:mod:`robots.leader`) and the mapper
benchmark's simulated leader (``convoy bench mapper --sim``) step this same class.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

__all__ = ["PathTracker"]

_TURN_IN_PLACE_RAD = 1.0
"""Pure pursuit turns on the spot when the lookahead point is this far off the heading."""
_TURN_GAIN = 2.0
"""Yaw rate per radian of heading error when turning on the spot (1/s)."""
_MIN_APPROACH_MPS = 0.03
"""Slowest speed while approaching the path's end, so the leader always gets there."""
_ARRIVED_M = 0.05
"""The end of a path is reached within this distance (then the leader waits)."""


class PathTracker:
    """Pure pursuit along a polyline path (map frame). Pure: no clock, no I/O.

    Args:
        lookahead_m: distance along the path from the robot's projection to the point steered
            at.
        cruise_mps: forward speed on straight stretches.
        max_omega_radps: yaw-rate limit; tight curves slow the robot so ``|ω| ≤`` this.
        decel_mps2: deceleration towards the path's end (``v ≤ √(2·a·d)``).
    """

    def __init__(self, *, lookahead_m: float, cruise_mps: float, max_omega_radps: float,
                 decel_mps2: float) -> None:
        self.lookahead_m = lookahead_m
        self.cruise_mps = cruise_mps
        self.max_omega_radps = max_omega_radps
        self.decel_mps2 = decel_mps2
        self._pts: list[tuple[float, float]] = []
        self._s: list[float] = []
        self._seg = 0

    @property
    def has_path(self) -> bool:
        """A path with at least one point is set."""
        return bool(self._pts)

    def set_path(self, points: Sequence[tuple[float, float]]) -> None:
        """Track ``points`` (x_m, y_m) from now on; an empty sequence means "stand still"."""
        pts: list[tuple[float, float]] = []
        for p in points:
            if not pts or math.hypot(p[0] - pts[-1][0], p[1] - pts[-1][1]) > 1e-6:
                pts.append((float(p[0]), float(p[1])))
        s = [0.0]
        for a, b in itertools.pairwise(pts):
            s.append(s[-1] + math.hypot(b[0] - a[0], b[1] - a[1]))
        self._pts, self._s, self._seg = pts, s, 0

    def _project(self, x: float, y: float) -> float:
        """Arc length of the point of the path nearest (x, y), searching forward only."""
        pts = self._pts
        if len(pts) == 1:
            return 0.0
        best_d2, best_s, best_seg = math.inf, 0.0, self._seg
        for i in range(self._seg, len(pts) - 1):
            (ax, ay), (bx, by) = pts[i], pts[i + 1]
            dx, dy = bx - ax, by - ay
            seg_len2 = dx * dx + dy * dy
            t = 0.0 if seg_len2 == 0 else max(0.0, min(1.0, ((x - ax) * dx + (y - ay) * dy)
                                                       / seg_len2))
            px, py = ax + t * dx, ay + t * dy
            d2 = (px - x) ** 2 + (py - y) ** 2
            if d2 < best_d2:
                best_d2, best_s, best_seg = d2, self._s[i] + t * math.sqrt(seg_len2), i
        self._seg = best_seg
        return best_s

    def _point_at(self, s: float) -> tuple[float, float]:
        pts, arc = self._pts, self._s
        if s >= arc[-1]:
            return pts[-1]
        i = max(self._seg, 0)
        while i < len(arc) - 2 and arc[i + 1] < s:
            i += 1
        span = arc[i + 1] - arc[i]
        t = 0.0 if span <= 0 else (s - arc[i]) / span
        (ax, ay), (bx, by) = pts[i], pts[i + 1]
        return ax + t * (bx - ax), ay + t * (by - ay)

    def remaining_m(self, x: float, y: float) -> float:
        """Path length left from the robot's projection to the end (m); 0 without a path."""
        if not self._pts:
            return 0.0
        return self._s[-1] - self._project(x, y)

    def command(self, x_m: float, y_m: float, yaw_rad: float) -> tuple[float, float]:
        """(v_mps, omega_radps) steering the robot at (x, y, yaw) along the path."""
        if not self._pts:
            return 0.0, 0.0
        end = self._pts[-1]
        if math.hypot(end[0] - x_m, end[1] - y_m) < _ARRIVED_M:
            return 0.0, 0.0
        s = self._project(x_m, y_m)
        remaining = self._s[-1] - s
        gx, gy = self._point_at(s + self.lookahead_m)
        c, sn = math.cos(yaw_rad), math.sin(yaw_rad)
        lx = c * (gx - x_m) + sn * (gy - y_m)
        ly = -sn * (gx - x_m) + c * (gy - y_m)
        alpha = math.atan2(ly, lx)
        if abs(alpha) > _TURN_IN_PLACE_RAD:
            w = max(-self.max_omega_radps, min(self.max_omega_radps, _TURN_GAIN * alpha))
            return 0.0, w
        dist2 = lx * lx + ly * ly
        kappa = 0.0 if dist2 <= 1e-12 else 2.0 * ly / dist2
        to_end = math.hypot(end[0] - x_m, end[1] - y_m)
        v = min(self.cruise_mps,
                max(_MIN_APPROACH_MPS, math.sqrt(2.0 * self.decel_mps2 * max(remaining, to_end))))
        if abs(kappa) > 1e-9:
            v = min(v, 0.8 * self.max_omega_radps / abs(kappa))
        v *= max(0.0, math.cos(alpha))
        return v, v * kappa
