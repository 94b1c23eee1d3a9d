"""Bounded pose history of the robot ahead, on the predecessor's own time line.

A follower takes its reference from where its predecessor *was*: at ``t - T`` (the paper's law
(5)), at a distance travelled, or at a "moving time" that stops counting while the predecessor
stands still. This module keeps the samples and answers those lookups in O(log n) with
:mod:`bisect`. It is pure Python (no numpy) because the robot agent imports it on a Raspberry Pi.

Times are seconds on the *predecessor's* clock (the stamps it broadcast), so a clock offset
between two robots never enters the lookups: the caller maps its own "now" onto that time line.

Size: One class and its lookups: interpolation, path lookup and extrapolation all read the same
bounded sample arrays, so they stay together.
"""

from __future__ import annotations

import math
from bisect import bisect_left, bisect_right
from enum import IntEnum
from typing import NamedTuple

from protocols.geometry import wrap_angle

__all__ = ["Coverage", "HistoryLookup", "PathLookup", "PoseHistory", "wrap_angle"]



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


class PathLookup(NamedTuple):
    """A point of the smoothed path (units in the field names)."""

    coverage: Coverage
    x_m: float
    y_m: float
    yaw_rad: float
    """Direction of travel of the smoothed path."""
    curvature_per_m: float
    """Signed curvature of the smoothed path (1/m, + = turning left)."""


_EMPTY_PATH = PathLookup(Coverage.EMPTY, 0.0, 0.0, 0.0, 0.0)
# The lookups (every tick) read their coverage from these: an attribute of an enum class
# costs about ten times a module name.
_INSIDE = Coverage.INSIDE
_BEFORE = Coverage.BEFORE
_AFTER = Coverage.AFTER
# The named tuples built at every tick are built with tuple.__new__ and all their fields in
# order: a named tuple's own constructor is a Python function, which costs about as much again.
_new = tuple.__new__
_remainder = math.remainder
_TAU = math.tau
# Re-sum the sliding smoother's window from scratch this often, so rounding cannot drift.
_RESUM_EVERY = 1000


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

    With ``smooth_half_window_s`` > 0 the history also keeps a *smoothed path*: every sample
    that has ``smooth_half_window_s`` of samples on both sides gets the centre value of a local
    quadratic least-squares fit (Savitzky–Golay) of x and y over that window, with the fit's
    direction of travel and curvature (:meth:`smoothed_at`). A quadratic fit reproduces a
    constant-curvature arc to fourth order and is unbiased at a curvature step, while the
    broadcast noise of ``n`` samples shrinks by about ``sqrt(9 / (4 n))``. The window's sums slide
    in O(1) per appended sample (re-summed every ``_RESUM_EVERY`` samples against rounding), so
    the cost does not depend on the window.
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
        "_sk",
        "_sm_centre",
        "_sm_end",
        "_sm_fit",
        "_sm_half",
        "_sm_half_s",
        "_sm_origin",
        "_sm_slides",
        "_sm_sums",
        "_sx",
        "_sy",
        "_syaw",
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
        smooth_half_window_s: float = 0.0,
    ) -> None:
        """Create an empty history.

        Args:
            max_duration_s: samples older than the newest minus this are dropped (s).
            max_samples: at most this many samples are kept.
            max_extrapolation_s: a lookup after the newest sample extrapolates with its speed
                and yaw rate at most this far (s).
            moving_speed_mps: speed at and above which moving time advances at full rate (m/s).
            duplicate_tol_s: two stamps closer than this are the same sample (s).
            smooth_half_window_s: half width of the smoothed path's fit window (s); 0 keeps
                no smoothed path (:meth:`smoothed_at` then reads the raw samples). The window
                in samples is fixed from the sample rate seen over the first samples.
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
        if not (smooth_half_window_s >= 0.0 and math.isfinite(smooth_half_window_s)):
            raise ValueError("smooth_half_window_s must be a finite number >= 0")
        self._sm_half_s = float(smooth_half_window_s)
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
        self._sx: list[float] = []
        self._sy: list[float] = []
        self._syaw: list[float] = []
        self._sk: list[float] = []
        # Sliding smoother: half window in samples (0 until the rate is known), index one past
        # the newest smoothed sample, centre and origin of the window sums, slides since the
        # last re-sum, and the sums themselves (see _smooth_newest).
        self._sm_half = 0
        self._sm_fit: tuple[int, int, float, float, float] = (0, 1, 0.0, 0.0, 0.0)
        self._sm_end = 0
        self._sm_centre = -1
        self._sm_origin = (0.0, 0.0, 0.0)
        self._sm_slides = 0
        self._sm_sums: list[float] = []

    def __len__(self) -> int:
        return len(self._t) - self._head

    @property
    def oldest_t_s(self) -> float | None:
        """Stamp of the oldest stored sample (s), or None when empty."""
        return self._t[self._head] if len(self._t) > self._head else None

    @property
    def max_extrapolation_s(self) -> float:
        """How far past the newest sample a lookup extrapolates (s)."""
        return self._max_extrapolation_s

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
        isfinite = math.isfinite
        if not (
            isfinite(t_s)
            and isfinite(x_m)
            and isfinite(y_m)
            and isfinite(yaw_rad)
            and isfinite(v_mps)
            and isfinite(omega_radps)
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
            speed = 0.5 * (abs(self._v[-1]) + abs(v))
            s = self._s[-1] + speed * dt
            wi = self._wi[-1] + 0.5 * (self._w[-1] + w) * dt
            rate = speed / self._moving_speed_mps
            m = self._m[-1] + dt * (rate if rate < 1.0 else 1.0)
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
        self._sx.append(x)
        self._sy.append(y)
        self._syaw.append(yaw)
        self._sk.append(w / v if abs(v) > self._moving_speed_mps else 0.0)
        if self._sm_half_s > 0.0:
            self._smooth_newest()
        else:
            self._sm_end = len(t)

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
            (self._sx, x),
            (self._sy, y),
            (self._syaw, yaw),
            (self._sk, w / v if abs(v) > self._moving_speed_mps else 0.0),
        ):
            seq.insert(i, value)
        self._resmooth_around(i)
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
                self._sx,
                self._sy,
                self._syaw,
                self._sk,
            ):
                del seq[:head]
            self._head = 0
            self._sm_end = max(self._sm_end - head, 0)
            self._sm_centre -= head

    # ------------------------------------------------------------------ smoothed path

    def _smooth_half_samples(self) -> int:
        """The fit window's half width in samples, fixed once ten sample intervals are seen."""
        if self._sm_half == 0 and len(self._t) - self._head >= 11:
            dt = (self._t[-1] - self._t[-11]) / 10.0
            if dt > 0.0:
                self._sm_half = max(2, round(self._sm_half_s / dt))
        return self._sm_half

    def _window_sums(self, c: int) -> list[float]:
        """Sums ``Σz, Σkz, Σk²z`` for z = t, x, y over the window centred on sample ``c``
        (k = offset in samples), against sample ``c`` as the origin, which is also set."""
        half = self._sm_half
        t, x, y = self._t, self._x, self._y
        t0, x0, y0 = t[c], x[c], y[c]
        at = bt = ct = ax = bx = cx = ay = by = cy = 0.0
        for k in range(-half, half + 1):
            j = c + k
            kk = k * k
            zt = t[j] - t0
            zx = x[j] - x0
            zy = y[j] - y0
            at += zt
            bt += k * zt
            ct += kk * zt
            ax += zx
            bx += k * zx
            cx += kk * zx
            ay += zy
            by += k * zy
            cy += kk * zy
        self._sm_origin = (t0, x0, y0)
        return [at, bt, ct, ax, bx, cx, ay, by, cy]

    def _write_centre(self, c: int, sums: list[float]) -> None:
        """Store the quadratic fit's centre point, direction and curvature for sample ``c``."""
        half = self._sm_half
        fit = self._sm_fit
        if fit[0] != half:
            # The fit's moments depend on the window alone: computed once per window.
            n_w = 2 * half + 1
            s2 = half * (half + 1) * n_w / 3.0
            s4 = s2 * (3 * half * half + 3 * half - 1) / 5.0
            fit = self._sm_fit = (half, n_w, s2, s4, n_w * s4 - s2 * s2)
        _, n_w, s2, s4, det = fit
        _, bt, _, ax, bx, cx, ay, by, cy = sums
        _, x0, y0 = self._sm_origin
        self._sx[c] = x0 + (s4 * ax - s2 * cx) / det
        self._sy[c] = y0 + (s4 * ay - s2 * cy) / det
        # Derivatives per sample: the curvature does not depend on the parametrisation.
        dx = bx / s2
        dy = by / s2
        step = math.hypot(dx, dy)
        if step > self._moving_speed_mps * bt / s2 > 0.0:
            ddx = 2.0 * (n_w * cx - s2 * ax) / det
            ddy = 2.0 * (n_w * cy - s2 * ay) / det
            self._sk[c] = (dx * ddy - dy * ddx) / (step * step * step)
        else:
            # Standing (or turning on the spot): the fit has no curvature.
            self._sk[c] = 0.0

    def _smooth_newest(self) -> None:
        """After an append: smooth the sample whose window the new sample completes."""
        # Every sample of every follower's history comes through here: the window once known
        # is read without a call, and the channels are bound to locals.
        half = self._sm_half or self._smooth_half_samples()
        if half == 0:
            return
        t, x, y = self._t, self._x, self._y
        n = len(t)
        c = n - 1 - half
        if c - half < self._head:
            return
        if self._sm_centre == c - 1 and self._sm_slides < _RESUM_EVERY:
            # Slide the window one sample: drop sample c-1-half, add sample n-1, and shift the
            # offsets k by one (Σ(k-1)z = Σkz - Σz, Σ(k-1)²z = Σk²z - 2Σkz + Σz).
            # Written out per channel (a loop over the three costs more than the sums); Σk²t
            # is never read, so it is not slid.
            sums = self._sm_sums
            t0, x0, y0 = self._sm_origin
            old = c - 1 - half
            hh = half * half
            at, bt, _, ax, bx, cx, ay, by, cy = sums
            zo = t[old] - t0
            zn = t[-1] - t0
            a_rest = at - zo
            b_rest = bt + half * zo
            sums[0] = a_rest + zn
            sums[1] = b_rest - a_rest + half * zn
            zo = x[old] - x0
            zn = x[-1] - x0
            a_rest = ax - zo
            b_rest = bx + half * zo
            sums[3] = a_rest + zn
            sums[4] = b_rest - a_rest + half * zn
            sums[5] = cx - hh * zo - 2.0 * b_rest + a_rest + hh * zn
            zo = y[old] - y0
            zn = y[-1] - y0
            a_rest = ay - zo
            b_rest = by + half * zo
            sums[6] = a_rest + zn
            sums[7] = b_rest - a_rest + half * zn
            sums[8] = cy - hh * zo - 2.0 * b_rest + a_rest + hh * zn
            self._sm_slides += 1
        else:
            self._sm_sums = self._window_sums(c)
            self._sm_slides = 0
        self._sm_centre = c
        self._write_centre(c, self._sm_sums)
        d = half // 4
        j = c - (d if d > 1 else 1)
        if j - (c - j) >= self._head:
            self._write_heading(j, c - j)
            self._sm_end = j + 1

    def _write_heading(self, j: int, d: int) -> None:
        """Direction of travel of smoothed sample ``j``: the chord from sample ``j-d`` to ``j+d``
        of the smoothed points. A chord of a parabola is parallel to its tangent at the middle,
        and this direction agrees with the smoothed points themselves even at a curvature step,
        where the fit's own derivative leads or lags (a follower steering on that derivative
        would settle beside the path)."""
        dx = self._sx[j + d] - self._sx[j - d]
        dy = self._sy[j + d] - self._sy[j - d]
        span_s = self._t[j + d] - self._t[j - d]
        if math.hypot(dx, dy) > self._moving_speed_mps * span_s > 0.0:
            self._syaw[j] = math.atan2(dy, dx)
        else:
            self._syaw[j] = self._yaw[j]

    def _resmooth_around(self, i: int) -> None:
        """After an out-of-order insert at index ``i``: recompute every smoothed sample whose
        window changed, from scratch (rare, O(window²))."""
        n = len(self._t)
        if self._sm_half_s <= 0.0:
            self._sm_end = n
            return
        self._sm_centre = -1
        half = self._sm_half
        if half == 0:
            return
        end = self._sm_end + 1 if i < self._sm_end else self._sm_end
        lo = max(self._head + half, min(i, end) - half)
        hi = n - 1 - half
        for c in range(lo, hi + 1):
            self._write_centre(c, self._window_sums(c))
        d = max(1, half // 4)
        for j in range(max(lo - d, self._head + d), hi - d + 1):
            self._write_heading(j, d)
        if hi >= lo:
            end = hi - d + 1
        self._sm_end = end

    def smoothed_at(self, t_s: float) -> PathLookup:
        """Point of the smoothed path at time ``t_s`` (s, predecessor time line).

        Linear interpolation between smoothed samples (direction along the shortest arc).
        After the newest smoothed sample (the newest ``smooth_half_window_s`` of samples are not
        smoothed yet): that sample, coverage AFTER; before the oldest: the oldest, coverage
        BEFORE. With smoothing off, or before the first smoothed sample, the raw samples are
        read (curvature = yaw rate / speed, 0 below the moving speed).
        """
        t = self._t
        head = self._head
        if len(t) == head:
            return _EMPTY_PATH
        end = self._sm_end
        if end <= head:
            raw = self.at(t_s)
            v = raw.v_mps
            kappa = raw.omega_radps / v if abs(v) > self._moving_speed_mps else 0.0
            return PathLookup(raw.coverage, raw.x_m, raw.y_m, raw.yaw_rad, kappa)
        sx, sy, syaw, sk = self._sx, self._sy, self._syaw, self._sk
        last = end - 1
        if t_s >= t[last]:
            cov = _AFTER if t_s > t[last] else _INSIDE
            return PathLookup(cov, sx[last], sy[last], syaw[last], sk[last])
        if t_s <= t[head]:
            cov = _BEFORE if t_s < t[head] else _INSIDE
            return PathLookup(cov, sx[head], sy[head], syaw[head], sk[head])
        j = bisect_right(t, t_s, head, end)
        i = j - 1
        a = (t_s - t[i]) / (t[j] - t[i])
        # wrap_angle written out (two lookups a tick): the stored directions are finite, so
        # its test for a non-finite angle is left out.
        dyaw = _remainder(syaw[j] - syaw[i], _TAU)
        if dyaw == -math.pi:
            dyaw = math.pi
        yaw = _remainder(syaw[i] + a * dyaw, _TAU)
        return _new(PathLookup, (
            _INSIDE,
            sx[i] + a * (sx[j] - sx[i]),
            sy[i] + a * (sy[j] - sy[i]),
            math.pi if yaw == -math.pi else yaw,
            sk[i] + a * (sk[j] - sk[i]),
        ))

    def curvature_at(self, t_s: float) -> float:
        """``smoothed_at(t_s).curvature_per_m``, without the rest of the point (1/m)."""
        t = self._t
        head = self._head
        if len(t) == head:
            return 0.0
        end = self._sm_end
        if end <= head:
            raw = self.at(t_s)
            v = raw.v_mps
            return raw.omega_radps / v if abs(v) > self._moving_speed_mps else 0.0
        sk = self._sk
        last = end - 1
        if t_s >= t[last]:
            return sk[last]
        if t_s <= t[head]:
            return sk[head]
        j = bisect_right(t, t_s, head, end)
        i = j - 1
        a = (t_s - t[i]) / (t[j] - t[i])
        return sk[i] + a * (sk[j] - sk[i])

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
        return self._sample(len(self._t) - 1, _INSIDE)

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
                return self._sample(n - 1, _INSIDE)
            dt = min(t_s - t[-1], self._max_extrapolation_s)
            v = self._v[-1]
            w = self._w[-1]
            yaw = self._yaw[-1]
            mid = yaw + 0.5 * w * dt
            return HistoryLookup(
                _AFTER,
                t[-1] + dt,
                self._x[-1] + v * dt * math.cos(mid),
                self._y[-1] + v * dt * math.sin(mid),
                wrap_angle(yaw + w * dt),
                v,
                w,
                self._s[-1] + abs(v) * dt,
            )
        if t_s <= t[head]:
            return self._sample(head, _BEFORE if t_s < t[head] else _INSIDE)
        i = bisect_right(t, t_s, head, n)
        return self._interp(i - 1, (t_s - t[i - 1]) / (t[i] - t[i - 1]), t_s)

    def _interp(self, i: int, a: float, t_s: float) -> HistoryLookup:
        j = i + 1
        x, y, yaw, v, w, s = self._x, self._y, self._yaw, self._v, self._w, self._s
        dyaw = wrap_angle(yaw[j] - yaw[i])
        return HistoryLookup(
            _INSIDE,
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
            # min(t_s - t[-1], max_extrapolation_s), written out (several lookups a tick).
            dt = t_s - t[-1]
            ext_s = self._max_extrapolation_s
            return channel[-1] + rate * (ext_s if ext_s < dt else dt)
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
        rate = abs(v_mps) / self._moving_speed_mps
        return rate if rate < 1.0 else 1.0  # min(), written out (twice a tick)

    def moving_time_at(self, t_s: float) -> float:
        """Moving time at ``t_s`` (s): time counted only while the predecessor moves."""
        if len(self._t) == self._head:
            return 0.0
        rate = abs(self._v[-1]) / self._moving_speed_mps
        return self._channel_at(self._m, t_s, rate if rate < 1.0 else 1.0)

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

    def mean_speed(self, t0_s: float, t1_s: float) -> float:
        """``mean_rates(t0_s, t1_s)[0]``, without the yaw rate (m/s)."""
        t = self._t
        if len(t) == self._head:
            return 0.0
        # The window clipped as mean_rates clips it, max() and min() written out (twice a
        # tick): `b if b > a else a` is max(a, b).
        lo = t[self._head]
        lo = lo if lo > t0_s else t0_s
        hi = t[-1] + self._max_extrapolation_s
        hi = hi if hi < t1_s else t1_s
        if hi - lo < 1e-6:
            return self.at(t0_s).v_mps
        s = self._s
        rate = abs(self._v[-1])
        return (self._channel_at(s, hi, rate) - self._channel_at(s, lo, rate)) / (hi - lo)

    def _pair_at(self, t_s: float) -> tuple[float, float]:
        """Distance and heading integral at ``t_s`` with one search (extrapolated after the
        newest sample with its speed and yaw rate)."""
        t = self._t
        s = self._s
        wi = self._wi
        if t_s >= t[-1]:
            dt = t_s - t[-1]
            ext_s = self._max_extrapolation_s
            dt = ext_s if ext_s < dt else dt
            return s[-1] + abs(self._v[-1]) * dt, wi[-1] + self._w[-1] * dt
        head = self._head
        if t_s <= t[head]:
            return s[head], wi[head]
        i = bisect_right(t, t_s, head, len(t)) - 1
        a = (t_s - t[i]) / (t[i + 1] - t[i])
        return s[i] + a * (s[i + 1] - s[i]), wi[i] + a * (wi[i + 1] - wi[i])
