"""Bounded pose history of the robot ahead, on the predecessor's own time line.

A follower takes its reference from where its predecessor *was*: at ``t - T`` (the paper's law
(5)), at a distance travelled, or at a "moving time" that stops counting while the predecessor
stands still. This module keeps the samples and answers those lookups in O(log n) with
:mod:`bisect`. It is pure Python (no numpy) because the robot agent imports it on a Raspberry Pi.

Times are seconds on the *predecessor's* clock (the stamps it broadcast), so a clock offset
between two robots never enters the lookups: the caller maps its own "now" onto that time line.
"""

from __future__ import annotations

import math
from bisect import bisect_left, bisect_right
from enum import IntEnum
from typing import NamedTuple

__all__ = ["Coverage", "HistoryLookup", "PoseHistory", "wrap_angle"]

_TWO_PI = 2.0 * math.pi


def wrap_angle(angle_rad: float) -> float:
    """Wrap an angle to [-pi, pi) (rad)."""
    return (angle_rad + math.pi) % _TWO_PI - math.pi


class Coverage(IntEnum):
    """Where a looked-up time fell relative to the stored samples."""

    INSIDE = 0
    """Between the oldest and the newest sample: interpolated."""
    BEFORE = 1
    """Older than the oldest sample: the oldest sample is returned."""
    AFTER = 2
    """Newer than the newest sample: extrapolated, at most ``max_extrapolation_s`` ahead."""
    EMPTY = 3
    """No sample stored: every value is zero."""


class HistoryLookup(NamedTuple):
    """A pose read from the history (units in the field names)."""

    coverage: Coverage
    t_s: float
    x_m: float
    y_m: float
    yaw_rad: float
    v_mps: float
    omega_radps: float
    s_m: float
    """Distance travelled since the first sample ever stored (integrated speed, m)."""


_EMPTY = HistoryLookup(Coverage.EMPTY, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


class PoseHistory:
    """Time-ordered predecessor samples with interpolation and distance/moving-time indices.

    Samples are ``(t_s, x_m, y_m, yaw_rad, v_mps, omega_radps)``. In-order samples are appended
    in O(1) amortised; an out-of-order sample is inserted in place (the cumulative channels after
    it are recomputed); a sample whose time equals a stored one within ``duplicate_tol_s`` is
    dropped. The buffer keeps at most ``max_samples`` samples spanning at most
    ``max_duration_s`` behind the newest one.

    Three cumulative channels are kept per sample, integrated from the broadcast speeds (not from
    differences of noisy positions, which would inflate them):

    - ``s_m``: distance travelled, ``∫|v| dt``;
    - heading integral ``∫ω dt``, so a windowed mean yaw rate costs two lookups;
    - moving time ``∫ min(1, |v| / moving_speed_mps) dt``: time that only advances while the
      predecessor moves, used to keep a time gap that does not collapse when it stops.
    """

    __slots__ = (
        "_duplicate_tol_s",
        "_head",
        "_m",
        "_max_duration_s",
        "_max_extrapolation_s",
        "_max_samples",
        "_moving_speed_mps",
        "_s",
        "_t",
        "_v",
        "_w",
        "_wi",
        "_x",
        "_y",
        "_yaw",
    )

    def __init__(
        self,
        *,
        max_duration_s: float = 30.0,
        max_samples: int = 4096,
        max_extrapolation_s: float = 0.2,
        moving_speed_mps: float = 0.02,
        duplicate_tol_s: float = 1e-6,
    ) -> None:
        """Create an empty history.

        Args:
            max_duration_s: samples older than the newest minus this are dropped (s).
            max_samples: at most this many samples are kept.
            max_extrapolation_s: a lookup after the newest sample extrapolates with its speed
                and yaw rate at most this far (s).
            moving_speed_mps: speed at and above which moving time advances at full rate (m/s).
            duplicate_tol_s: two stamps closer than this are the same sample (s).
        """
        if max_duration_s <= 0.0 or max_samples < 2:
            raise ValueError("max_duration_s must be > 0 and max_samples >= 2")
        if moving_speed_mps <= 0.0:
            raise ValueError("moving_speed_mps must be > 0")
        self._max_duration_s = float(max_duration_s)
        self._max_samples = int(max_samples)
        self._max_extrapolation_s = max(0.0, float(max_extrapolation_s))
        self._moving_speed_mps = float(moving_speed_mps)
        self._duplicate_tol_s = float(duplicate_tol_s)
        self.clear()

    # ------------------------------------------------------------------ storage

    def clear(self) -> None:
        """Forget every sample."""
        self._head = 0
        self._t: list[float] = []
        self._x: list[float] = []
        self._y: list[float] = []
        self._yaw: list[float] = []
        self._v: list[float] = []
        self._w: list[float] = []
        self._s: list[float] = []
        self._wi: list[float] = []
        self._m: list[float] = []

    def __len__(self) -> int:
        return len(self._t) - self._head

    @property
    def oldest_t_s(self) -> float | None:
        """Stamp of the oldest stored sample (s), or None when empty."""
        return self._t[self._head] if len(self._t) > self._head else None

    @property
    def newest_v_mps(self) -> float:
        """Speed of the newest stored sample (m/s); 0 when empty."""
        return self._v[-1] if len(self._t) > self._head else 0.0

    @property
    def newest_t_s(self) -> float | None:
        """Stamp of the newest stored sample (s), or None when empty."""
        return self._t[-1] if len(self._t) > self._head else None

    def add(
        self,
        t_s: float,
        x_m: float,
        y_m: float,
        yaw_rad: float,
        v_mps: float = 0.0,
        omega_radps: float = 0.0,
    ) -> bool:
        """Store one sample; return False when it was dropped (duplicate, too old or not finite).

        Args:
            t_s: stamp on the predecessor's time line (s).
            x_m, y_m: position (m). yaw_rad: heading (rad, any branch).
            v_mps: forward speed (m/s). omega_radps: yaw rate (rad/s).
        """
        if not (
            math.isfinite(t_s)
            and math.isfinite(x_m)
            and math.isfinite(y_m)
            and math.isfinite(yaw_rad)
            and math.isfinite(v_mps)
            and math.isfinite(omega_radps)
        ):
            return False
        t = self._t
        head = self._head
        n = len(t)
        if n == head or t_s > t[-1] + self._duplicate_tol_s:
            self._append(t_s, x_m, y_m, yaw_rad, v_mps, omega_radps)
        else:
            if t_s < t[-1] - self._max_duration_s:
                return False
            i = bisect_left(t, t_s, head, n)
            tol = self._duplicate_tol_s
            if (i < n and t[i] - t_s <= tol) or (i > head and t_s - t[i - 1] <= tol):
                return False
            self._insert(i, t_s, x_m, y_m, yaw_rad, v_mps, omega_radps)
        self._trim()
        return True

    def _append(self, t_s: float, x: float, y: float, yaw: float, v: float, w: float) -> None:
        t = self._t
        if len(t) > self._head:
            dt = t_s - t[-1]
            v0 = self._v[-1]
            s = self._s[-1] + 0.5 * (abs(v0) + abs(v)) * dt
            wi = self._wi[-1] + 0.5 * (self._w[-1] + w) * dt
            m = self._m[-1] + dt * min(1.0, 0.5 * (abs(v0) + abs(v)) / self._moving_speed_mps)
        else:
            s = wi = m = 0.0
        t.append(t_s)
        self._x.append(x)
        self._y.append(y)
        self._yaw.append(yaw)
        self._v.append(v)
        self._w.append(w)
        self._s.append(s)
        self._wi.append(wi)
        self._m.append(m)

    def _insert(
        self, i: int, t_s: float, x: float, y: float, yaw: float, v: float, w: float
    ) -> None:
        for seq, value in (
            (self._t, t_s),
            (self._x, x),
            (self._y, y),
            (self._yaw, yaw),
            (self._v, v),
            (self._w, w),
            (self._s, 0.0),
            (self._wi, 0.0),
            (self._m, 0.0),
        ):
            seq.insert(i, value)
        # The cumulative channels after the new sample change; rebuild them from its predecessor.
        t, vv, ww, s, wi, m = self._t, self._v, self._w, self._s, self._wi, self._m
        v_move = self._moving_speed_mps
        start = max(i, self._head + 1)
        if i == self._head:
            # A new oldest sample keeps the old oldest one's cumulative values as the origin.
            nxt = i + 1
            dt = t[nxt] - t[i]
            s[i] = s[nxt] - 0.5 * (abs(vv[i]) + abs(vv[nxt])) * dt
            wi[i] = wi[nxt] - 0.5 * (ww[i] + ww[nxt]) * dt
            m[i] = m[nxt] - dt * min(1.0, 0.5 * (abs(vv[i]) + abs(vv[nxt])) / v_move)
            return
        for k in range(start, len(t)):
            dt = t[k] - t[k - 1]
            speed = 0.5 * (abs(vv[k - 1]) + abs(vv[k]))
            s[k] = s[k - 1] + speed * dt
            wi[k] = wi[k - 1] + 0.5 * (ww[k - 1] + ww[k]) * dt
            m[k] = m[k - 1] + dt * min(1.0, speed / v_move)

    def _trim(self) -> None:
        t = self._t
        n = len(t)
        limit_t = t[-1] - self._max_duration_s
        head = self._head
        while n - head > 2 and (t[head] < limit_t or n - head > self._max_samples):
            head += 1
        self._head = head
        # Compact rarely so that dropping from the front stays O(1) amortised.
        if head > 512 and head * 2 > n:
            for seq in (
                self._t,
                self._x,
                self._y,
                self._yaw,
                self._v,
                self._w,
                self._s,
                self._wi,
                self._m,
            ):
                del seq[:head]
            self._head = 0

    # ------------------------------------------------------------------ lookups

    def _sample(self, i: int, coverage: Coverage) -> HistoryLookup:
        return HistoryLookup(
            coverage,
            self._t[i],
            self._x[i],
            self._y[i],
            self._yaw[i],
            self._v[i],
            self._w[i],
            self._s[i],
        )

    def newest(self) -> HistoryLookup:
        """The newest stored sample (coverage INSIDE), or an EMPTY lookup."""
        if len(self._t) == self._head:
            return _EMPTY
        return self._sample(len(self._t) - 1, Coverage.INSIDE)

    def at(self, t_s: float) -> HistoryLookup:
        """Pose at time ``t_s`` (s, predecessor time line).

        Inside the stored span: linear interpolation (yaw along the shortest arc). Before the
        oldest sample: the oldest sample, coverage BEFORE. After the newest: unicycle
        extrapolation with the newest speed and yaw rate for at most ``max_extrapolation_s``,
        coverage AFTER.
        """
        t = self._t
        head = self._head
        n = len(t)
        if n == head:
            return _EMPTY
        if t_s >= t[-1]:
            if t_s == t[-1]:
                return self._sample(n - 1, Coverage.INSIDE)
            dt = min(t_s - t[-1], self._max_extrapolation_s)
            v = self._v[-1]
            w = self._w[-1]
            yaw = self._yaw[-1]
            mid = yaw + 0.5 * w * dt
            return HistoryLookup(
                Coverage.AFTER,
                t[-1] + dt,
                self._x[-1] + v * dt * math.cos(mid),
                self._y[-1] + v * dt * math.sin(mid),
                wrap_angle(yaw + w * dt),
                v,
                w,
                self._s[-1] + abs(v) * dt,
            )
        if t_s <= t[head]:
            return self._sample(head, Coverage.BEFORE if t_s < t[head] else Coverage.INSIDE)
        i = bisect_right(t, t_s, head, n)
        return self._interp(i - 1, (t_s - t[i - 1]) / (t[i] - t[i - 1]), t_s)

    def _interp(self, i: int, a: float, t_s: float) -> HistoryLookup:
        j = i + 1
        x, y, yaw, v, w, s = self._x, self._y, self._yaw, self._v, self._w, self._s
        dyaw = (yaw[j] - yaw[i] + math.pi) % _TWO_PI - math.pi
        return HistoryLookup(
            Coverage.INSIDE,
            t_s,
            x[i] + a * (x[j] - x[i]),
            y[i] + a * (y[j] - y[i]),
            wrap_angle(yaw[i] + a * dyaw),
            v[i] + a * (v[j] - v[i]),
            w[i] + a * (w[j] - w[i]),
            s[i] + a * (s[j] - s[i]),
        )

    def _channel_at(self, channel: list[float], t_s: float, rate: float) -> float:
        """Cumulative channel at ``t_s``, extrapolated after the newest sample with ``rate``."""
        t = self._t
        head = self._head
        n = len(t)
        if t_s >= t[-1]:
            return channel[-1] + rate * min(t_s - t[-1], self._max_extrapolation_s)
        if t_s <= t[head]:
            return channel[head]
        i = bisect_right(t, t_s, head, n) - 1
        a = (t_s - t[i]) / (t[i + 1] - t[i])
        return channel[i] + a * (channel[i + 1] - channel[i])

    def _time_at(self, channel: list[float], value: float) -> float:
        """Earliest time at which a non-decreasing cumulative channel reaches ``value``."""
        t = self._t
        head = self._head
        n = len(t)
        if value <= channel[head]:
            return t[head]
        if value >= channel[-1]:
            return t[-1]
        i = bisect_left(channel, value, head, n)
        c0 = channel[i - 1]
        c1 = channel[i]
        a = (value - c0) / (c1 - c0) if c1 > c0 else 0.0
        return t[i - 1] + a * (t[i] - t[i - 1])

    def distance_at(self, t_s: float) -> float:
        """Distance travelled at time ``t_s`` (m); 0 when empty."""
        if len(self._t) == self._head:
            return 0.0
        return self._channel_at(self._s, t_s, abs(self._v[-1]))

    def time_at_distance(self, s_m: float) -> float:
        """Earliest stored time at which the distance travelled reached ``s_m`` (s), clamped to
        the stored span. Raises LookupError when empty."""
        if len(self._t) == self._head:
            raise LookupError("empty history")
        return self._time_at(self._s, s_m)

    def at_distance(self, s_m: float) -> HistoryLookup:
        """Pose where the distance travelled was ``s_m`` (m), clamped to the stored span."""
        if len(self._t) == self._head:
            return _EMPTY
        lookup = self.at(self._time_at(self._s, s_m))
        if s_m < self._s[self._head]:
            return lookup._replace(coverage=Coverage.BEFORE)
        if s_m > self._s[-1]:
            return lookup._replace(coverage=Coverage.AFTER)
        return lookup

    def arc_length_m(self) -> float:
        """Length of the stored path, oldest to newest (m)."""
        if len(self._t) == self._head:
            return 0.0
        return self._s[-1] - self._s[self._head]

    def moving_rate(self, v_mps: float) -> float:
        """Rate at which moving time advances at speed ``v_mps``: ``min(1, |v| / moving_speed)``."""
        return min(1.0, abs(v_mps) / self._moving_speed_mps)

    def moving_time_at(self, t_s: float) -> float:
        """Moving time at ``t_s`` (s): time counted only while the predecessor moves."""
        if len(self._t) == self._head:
            return 0.0
        rate = min(1.0, abs(self._v[-1]) / self._moving_speed_mps)
        return self._channel_at(self._m, t_s, rate)

    def time_at_moving_time(self, m_s: float) -> float:
        """Earliest stored time whose moving time reached ``m_s`` (s), clamped to the span.
        Raises LookupError when empty."""
        if len(self._t) == self._head:
            raise LookupError("empty history")
        return self._time_at(self._m, m_s)

    def mean_rates(self, t0_s: float, t1_s: float) -> tuple[float, float]:
        """Mean speed (m/s) and mean yaw rate (rad/s) over ``[t0_s, t1_s]``.

        Computed from the cumulative integrals, so the cost does not depend on the window. The
        window is clipped to the stored span (plus the extrapolation bound); a window that
        collapses returns the rates interpolated at ``t0_s``.
        """
        t = self._t
        if len(t) == self._head:
            return 0.0, 0.0
        lo = max(t0_s, t[self._head])
        hi = min(t1_s, t[-1] + self._max_extrapolation_s)
        if hi - lo < 1e-6:
            sample = self.at(t0_s)
            return sample.v_mps, sample.omega_radps
        s0, wi0 = self._pair_at(lo)
        s1, wi1 = self._pair_at(hi)
        span = hi - lo
        return (s1 - s0) / span, (wi1 - wi0) / span

    def _pair_at(self, t_s: float) -> tuple[float, float]:
        """Distance and heading integral at ``t_s`` with one search (extrapolated after the
        newest sample with its speed and yaw rate)."""
        t = self._t
        s = self._s
        wi = self._wi
        if t_s >= t[-1]:
            dt = min(t_s - t[-1], self._max_extrapolation_s)
            return s[-1] + abs(self._v[-1]) * dt, wi[-1] + self._w[-1] * dt
        head = self._head
        if t_s <= t[head]:
            return s[head], wi[head]
        i = bisect_right(t, t_s, head, len(t)) - 1
        a = (t_s - t[i]) / (t[i + 1] - t[i])
        return s[i] + a * (s[i + 1] - s[i]), wi[i] + a * (wi[i + 1] - wi[i])
