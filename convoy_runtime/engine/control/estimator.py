"""A follower's pose EKF: wheel odometry plus a relative fix on the robot ahead.

State ``(x_m, y_m, yaw_rad)`` with a 3x3 covariance, written out with explicit small-matrix
arithmetic (no numpy: the agent runs this on a Raspberry Pi). Prediction integrates wheel
odometry ``(v, ω, dt)`` with process noise proportional to the motion. The update takes a
measurement of the predecessor relative to this robot (range, bearing and optionally relative
yaw, e.g. from a laser scanner) together with the predecessor's *broadcast* pose estimate and
its covariance: the predecessor's uncertainty is propagated into the measurement noise, which
is why errors accumulate down the column (the paper's Fig. 4). Cross-correlations between
robots are not tracked, so a long column grows overconfident.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from convoy_runtime.engine.control.history import wrap_angle

__all__ = ["PoseEkf"]

Mat = list[list[float]]


def _mat(flat: Sequence[float], n: int) -> Mat:
    return [[float(flat[r * n + c]) for c in range(n)] for r in range(n)]


def _mul(a: Mat, b: Mat) -> Mat:
    inner = len(b)
    cols = len(b[0])
    return [[sum(row[k] * b[k][c] for k in range(inner)) for c in range(cols)] for row in a]


def _t(a: Mat) -> Mat:
    return [list(col) for col in zip(*a, strict=True)]


def _add(a: Mat, b: Mat) -> Mat:
    return [[x + y for x, y in zip(ra, rb, strict=True)] for ra, rb in zip(a, b, strict=True)]


def _inv(a: Mat) -> Mat:
    """Inverse of a 2x2 or 3x3 matrix (explicit cofactors)."""
    if len(a) == 2:
        (p, q), (r, s) = a
        det = p * s - q * r
        if abs(det) < 1e-300:
            raise ZeroDivisionError("singular 2x2 matrix")
        return [[s / det, -q / det], [-r / det, p / det]]
    (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = a
    co00 = b1 * c2 - b2 * c1
    co01 = b2 * c0 - b0 * c2
    co02 = b0 * c1 - b1 * c0
    det = a0 * co00 + a1 * co01 + a2 * co02
    if abs(det) < 1e-300:
        raise ZeroDivisionError("singular 3x3 matrix")
    inv_det = 1.0 / det
    return [
        [co00 * inv_det, (a2 * c1 - a1 * c2) * inv_det, (a1 * b2 - a2 * b1) * inv_det],
        [co01 * inv_det, (a0 * c2 - a2 * c0) * inv_det, (a2 * b0 - a0 * b2) * inv_det],
        [co02 * inv_det, (a1 * c0 - a0 * c1) * inv_det, (a0 * b1 - a1 * b0) * inv_det],
    ]


class PoseEkf:
    """Extended Kalman filter for one robot's planar pose."""

    __slots__ = ("_p", "_x", "odom_omega_sigma_radps", "odom_v_sigma_frac", "odom_yaw_sigma_frac")

    def __init__(
        self,
        *,
        x_m: float,
        y_m: float,
        yaw_rad: float,
        covariance: Sequence[float] = (1e-4, 0.0, 0.0, 0.0, 1e-4, 0.0, 0.0, 0.0, 1e-4),
        odom_v_sigma_frac: float = 0.02,
        odom_omega_sigma_radps: float = 0.01,
        odom_yaw_sigma_frac: float = 0.02,
    ) -> None:
        """Start at a known pose.

        Args:
            x_m, y_m, yaw_rad: initial pose.
            covariance: initial 3x3 covariance, row-major 9 floats (m², m·rad, rad²).
            odom_v_sigma_frac: 1-σ speed error of one odometry sample, fraction of the speed.
            odom_omega_sigma_radps: 1-σ yaw-rate error of one odometry sample (rad/s).
            odom_yaw_sigma_frac: 1-σ yaw-rate error of one sample per unit speed (rad/m).
        """
        if len(covariance) != 9:
            raise ValueError("covariance must hold 9 floats (row-major 3x3)")
        self._x = [float(x_m), float(y_m), wrap_angle(float(yaw_rad))]
        self._p = _mat(covariance, 3)
        self.odom_v_sigma_frac = float(odom_v_sigma_frac)
        self.odom_omega_sigma_radps = float(odom_omega_sigma_radps)
        self.odom_yaw_sigma_frac = float(odom_yaw_sigma_frac)

    @property
    def pose(self) -> tuple[float, float, float]:
        """Current estimate ``(x_m, y_m, yaw_rad)``."""
        return self._x[0], self._x[1], self._x[2]

    @property
    def covariance(self) -> tuple[float, ...]:
        """Current 3x3 covariance, row-major 9 floats."""
        return tuple(v for row in self._p for v in row)

    def position_sigma_m(self) -> float:
        """sqrt(trace of the position block) (m): a one-number uncertainty."""
        return math.sqrt(max(self._p[0][0] + self._p[1][1], 0.0))

    def predict(self, v_mps: float, omega_radps: float, dt_s: float) -> None:
        """Integrate odometry ``(v, ω)`` over ``dt_s`` (s) and grow the covariance."""
        if dt_s <= 0.0:
            return
        x, y, yaw = self._x
        mid = yaw + 0.5 * omega_radps * dt_s
        c = math.cos(mid)
        s = math.sin(mid)
        ds = v_mps * dt_s
        self._x = [x + ds * c, y + ds * s, wrap_angle(yaw + omega_radps * dt_s)]
        f = [[1.0, 0.0, -ds * s], [0.0, 1.0, ds * c], [0.0, 0.0, 1.0]]
        g = [[dt_s * c, 0.0], [dt_s * s, 0.0], [0.0, dt_s]]
        sv = self.odom_v_sigma_frac * abs(v_mps)
        sw = self.odom_omega_sigma_radps + self.odom_yaw_sigma_frac * abs(v_mps)
        # The sigmas are per odometry sample (independent from one sample to the next).
        q = [[sv * sv, 0.0], [0.0, sw * sw]]
        gqg = _mul(_mul(g, q), _t(g))
        self._p = _add(_mul(_mul(f, self._p), _t(f)), gqg)

    def update_relative(
        self,
        *,
        range_m: float,
        bearing_rad: float,
        range_sigma_m: float,
        bearing_sigma_rad: float,
        predecessor_pose: Sequence[float],
        predecessor_covariance: Sequence[float],
        relative_yaw_rad: float | None = None,
        relative_yaw_sigma_rad: float = 0.05,
    ) -> bool:
        """Fuse a relative fix on the robot ahead; return False when the fix was rejected.

        Args:
            range_m, bearing_rad: the predecessor's position in this robot's frame (polar).
            range_sigma_m, bearing_sigma_rad: their 1-σ noise.
            predecessor_pose: its broadcast estimate ``(x_m, y_m, yaw_rad)`` at the same time.
            predecessor_covariance: its 3x3 covariance, row-major 9 floats.
            relative_yaw_rad: optional measured ``yaw_pred - yaw_self`` with its 1-σ noise.
        """
        if not (range_m > 1e-3 and math.isfinite(bearing_rad)):
            return False
        xp, yp, yawp = (float(v) for v in predecessor_pose)
        x, y, yaw = self._x
        dx = xp - x
        dy = yp - y
        r2 = dx * dx + dy * dy
        if r2 < 1e-6:
            return False
        r = math.sqrt(r2)
        innov = [range_m - r, wrap_angle(bearing_rad - (math.atan2(dy, dx) - yaw))]
        h = [[-dx / r, -dy / r, 0.0], [dy / r2, -dx / r2, -1.0]]
        # Jacobian with respect to the predecessor's pose, to carry its covariance along.
        j = [[dx / r, dy / r, 0.0], [-dy / r2, dx / r2, 0.0]]
        noise = [range_sigma_m**2, bearing_sigma_rad**2]
        if relative_yaw_rad is not None:
            innov.append(wrap_angle(relative_yaw_rad - (yawp - yaw)))
            h.append([0.0, 0.0, -1.0])
            j.append([0.0, 0.0, 1.0])
            noise.append(relative_yaw_sigma_rad**2)
        n = len(innov)
        r_eff = _mul(_mul(j, _mat(predecessor_covariance, 3)), _t(j))
        for k in range(n):
            r_eff[k][k] += noise[k]
        p = self._p
        ht = _t(h)
        s_mat = _add(_mul(_mul(h, p), ht), r_eff)
        try:
            s_inv = _inv(s_mat)
        except ZeroDivisionError:
            return False
        k_gain = _mul(_mul(p, ht), s_inv)
        corr = [sum(k_gain[row][c] * innov[c] for c in range(n)) for row in range(3)]
        self._x = [x + corr[0], y + corr[1], wrap_angle(yaw + corr[2])]
        # Joseph form keeps the covariance symmetric and positive under rounding.
        kh = _mul(k_gain, h)
        i_kh = [[(1.0 if r_ == c else 0.0) - kh[r_][c] for c in range(3)] for r_ in range(3)]
        self._p = _add(
            _mul(_mul(i_kh, p), _t(i_kh)), _mul(_mul(k_gain, r_eff), _t(k_gain))
        )
        return True
