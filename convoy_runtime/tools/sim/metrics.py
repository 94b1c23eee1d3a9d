"""Convoy metrics from ground-truth trajectories (laptop side, numpy + scipy).

Every follower is measured against the *leader's* path (the straight pre-history the column
starts on, then the leader's true trajectory). Sign convention of the signed cross-track
error: positive = left of the leader's direction of travel, so in a left turn positive means
inside the turn, in a right turn outside.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

__all__ = [
    "CentreLine",
    "CrossTrack",
    "body_gaps_m",
    "circle_radius_m",
    "gap_series_m",
    "omega_total_variation",
    "restart_delays_s",
    "steady_circle_radius_m",
    "time_gap_error_s",
    "wall_contacts",
]


@dataclass(frozen=True, slots=True)
class CrossTrack:
    """Cross-track error of one trajectory against a reference path (m)."""

    rms_m: float
    max_m: float
    signed_mean_m: float
    signed_m: np.ndarray
    """Signed error at every sample (+ = left of the path's direction)."""


class CentreLine:
    """The line a trajectory is measured against (the leader's path, a predecessor's, a
    corridor's centre): a polyline with exact point-to-segment distances and the time of every
    vertex. Not :class:`protocols.messages.PathReference`, the follower law's reference on the
    wire."""

    def __init__(self, x_m: np.ndarray, y_m: np.ndarray, t_s: np.ndarray | None = None) -> None:
        """``x_m``, ``y_m``: vertices in order of travel; ``t_s``: their times (optional).
        Repeated vertices (a robot standing still) are dropped."""
        pts = np.column_stack([np.asarray(x_m, float), np.asarray(y_m, float)])
        times = np.arange(len(pts), dtype=float) if t_s is None else np.asarray(t_s, float)
        keep = np.ones(len(pts), dtype=bool)
        if len(pts) > 1:
            keep[1:] = np.hypot(*(pts[1:] - pts[:-1]).T) > 1e-9
        self.points = pts[keep]
        self.times = times[keep]
        if len(self.points) < 2:
            raise ValueError("a path needs at least two distinct points")
        self._tree = cKDTree(self.points)

    def project(self, x_m: np.ndarray, y_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed distance (m, + = left) of each query point to the path, and the path time at
        the foot of the perpendicular (interpolated between the vertices' times)."""
        q = np.column_stack([np.asarray(x_m, float), np.asarray(y_m, float)])
        _, idx = self._tree.query(q)
        n = len(self.points)
        best_d = np.full(len(q), np.inf)
        best_signed = np.zeros(len(q))
        best_t = np.zeros(len(q))
        # The nearest point lies on one of the two segments touching the nearest vertex.
        for off in (-1, 0):
            i0 = np.clip(idx + off, 0, n - 2)
            a = self.points[i0]
            b = self.points[i0 + 1]
            ab = b - a
            ab2 = np.einsum("ij,ij->i", ab, ab)
            u = np.clip(np.einsum("ij,ij->i", q - a, ab) / ab2, 0.0, 1.0)
            foot = a + u[:, None] * ab
            d = np.hypot(*(q - foot).T)
            cross = ab[:, 0] * (q[:, 1] - a[:, 1]) - ab[:, 1] * (q[:, 0] - a[:, 0])
            better = d < best_d
            best_d = np.where(better, d, best_d)
            best_signed = np.where(better, np.where(cross >= 0.0, d, -d), best_signed)
            t = self.times[i0] + u * (self.times[i0 + 1] - self.times[i0])
            best_t = np.where(better, t, best_t)
        return best_signed, best_t

    def cross_track(self, x_m: np.ndarray, y_m: np.ndarray) -> CrossTrack:
        """RMS, max and signed mean of the distance of a trajectory to this path."""
        signed, _ = self.project(x_m, y_m)
        return CrossTrack(
            rms_m=float(np.sqrt(np.mean(signed**2))),
            max_m=float(np.max(np.abs(signed))),
            signed_mean_m=float(np.mean(signed)),
            signed_m=signed,
        )


def gap_series_m(x_a: np.ndarray, y_a: np.ndarray, x_b: np.ndarray, y_b: np.ndarray) -> np.ndarray:
    """Centre-to-centre distance between two robots at every sample (m)."""
    return np.hypot(np.asarray(x_a) - np.asarray(x_b), np.asarray(y_a) - np.asarray(y_b))


def body_gaps_m(x_m: np.ndarray, y_m: np.ndarray, robot_radius_m: float
                ) -> tuple[np.ndarray, tuple[int, int, int]]:
    """All-pairs body-to-body gaps of trajectories ``[robot, step]`` (m).

    Returns each robot's smallest gap to any other robot over the run, and ``(i, j, step)``
    of the smallest gap of all (``(0, 0, 0)`` with fewer than two robots).
    """
    x = np.asarray(x_m, float)
    y = np.asarray(y_m, float)
    n = x.shape[0]
    per = np.full(n, np.inf)
    best = (np.inf, (0, 0, 0))
    for i in range(n - 1):
        d = np.hypot(x[i + 1:] - x[i], y[i + 1:] - y[i]) - 2.0 * robot_radius_m
        low = d.min(axis=1)
        per[i] = min(per[i], float(low.min()))
        per[i + 1:] = np.minimum(per[i + 1:], low)
        j = int(np.argmin(low))
        if low[j] < best[0]:
            best = (float(low[j]), (i, i + 1 + j, int(np.argmin(d[j]))))
    return per, best[1]


def omega_total_variation(omega_radps: np.ndarray, duration_s: float) -> float:
    """Total variation of a yaw-rate series per second of run: ``sum |Δω| / duration``
    (rad/s per s). Measures oscillation: a smooth profile scores its net changes only."""
    if duration_s <= 0.0 or len(omega_radps) < 2:
        return 0.0
    return float(np.sum(np.abs(np.diff(omega_radps))) / duration_s)


def time_gap_error_s(
    t_s: np.ndarray,
    x_m: np.ndarray,
    y_m: np.ndarray,
    v_mps: np.ndarray,
    predecessor: CentreLine,
    delay_s: float,
    *,
    moving_mps: float = 0.02,
) -> float:
    """Median over moving samples of (time since the predecessor was at the follower's place)
    minus T (s). The median keeps the few samples at a self-crossing path (figure-eight) from
    dominating; standing samples are left out because the time gap grows while stopped."""
    moving = np.abs(np.asarray(v_mps)) > moving_mps
    if not np.any(moving):
        return 0.0
    _, t_pred = predecessor.project(np.asarray(x_m)[moving], np.asarray(y_m)[moving])
    return float(np.median(np.asarray(t_s)[moving] - t_pred) - delay_s)


def wall_contacts(
    centre_line: CentreLine, x_m: np.ndarray, y_m: np.ndarray, *, width_m: float,
    robot_radius_m: float
) -> int:
    """Number of times a robot's body enters a wall of a corridor of ``width_m`` centred on
    ``centre_line`` (rising edges of ``|offset| + radius > width / 2``)."""
    signed, _ = centre_line.project(x_m, y_m)
    touching = np.abs(signed) + robot_radius_m > 0.5 * width_m
    return int(np.count_nonzero(touching[1:] & ~touching[:-1]) + int(touching[0]))


def circle_radius_m(x_m: np.ndarray, y_m: np.ndarray) -> float:
    """Radius of the least-squares (Kåsa) circle through the points (m)."""
    x = np.asarray(x_m, float)
    y = np.asarray(y_m, float)
    xm, ym = x.mean(), y.mean()
    u, w = x - xm, y - ym
    a = np.column_stack([u, w, np.ones_like(u)])
    b = u**2 + w**2
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    cx, cy, c = sol[0] / 2.0, sol[1] / 2.0, sol[2]
    return float(math.sqrt(c + cx * cx + cy * cy))


def steady_circle_radius_m(
    t_s: np.ndarray,
    x_m: np.ndarray,
    y_m: np.ndarray,
    omega_radps: np.ndarray,
    omega_circle_radps: float,
    *,
    settle_s: float = 10.0,
    tolerance: float = 0.05,
) -> float | None:
    """Radius of a robot's steady circle: the longest run of samples whose yaw rate is within
    ``tolerance`` (relative) of ``omega_circle_radps``, minus its first ``settle_s``, fitted
    with :func:`circle_radius_m`. None when no run is long enough."""
    on = np.abs(np.asarray(omega_radps) - omega_circle_radps) <= tolerance * abs(omega_circle_radps)
    if not np.any(on):
        return None
    edges = np.flatnonzero(np.diff(np.concatenate([[0], on.astype(np.int8), [0]])))
    starts, ends = edges[::2], edges[1::2]
    longest = int(np.argmax(ends - starts))
    t = np.asarray(t_s)
    lo = np.searchsorted(t, t[starts[longest]] + settle_s)
    hi = ends[longest]
    if hi - lo < 10:
        return None
    return circle_radius_m(x_m[lo:hi], y_m[lo:hi])


def restart_delays_s(
    t_s: np.ndarray,
    v_ref_mps: np.ndarray,
    v_mps: np.ndarray,
    *,
    stop_mps: float = 0.005,
    go_mps: float = 0.02,
) -> list[float]:
    """For every restart of a reference robot (speed rising through ``go_mps`` after having
    been below ``stop_mps``), the time until the other robot next rises through ``go_mps``
    after a stop of its own, before the reference's next restart (s); 0 when it had not
    stopped. Empty when the reference never restarts."""
    t = np.asarray(t_s)

    def restarts(v: np.ndarray) -> list[float]:
        out = []
        stopped = False
        for k in range(len(v)):
            if abs(v[k]) < stop_mps:
                stopped = True
            elif stopped and abs(v[k]) > go_mps:
                out.append(float(t[k]))
                stopped = False
        return out

    ref = restarts(np.asarray(v_ref_mps))
    own = restarts(np.asarray(v_mps))
    delays = []
    for n, t_ref in enumerate(ref):
        t_next = ref[n + 1] if n + 1 < len(ref) else math.inf
        match = [t_own for t_own in own if t_ref - 1e-9 <= t_own < t_next]
        delays.append(match[0] - t_ref if match else 0.0)
    return delays
