"""2D ray casting against wall segments and circular robots, for the simulated laser scanner.

:func:`cast_rays` answers "how far does each beam travel before it hits something". It uses a
vectorised numpy path when numpy is importable (the world runs on the laptop) and a pure-Python
path otherwise, with the same results; measured figures are in ``docs/urg.md``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

__all__ = ["Circle", "Segment", "cast_rays", "numpy_available"]

#: A wall from ``(x0_m, y0_m)`` to ``(x1_m, y1_m)``.
Segment = tuple[float, float, float, float]
#: A circular obstacle (a robot): centre ``(x_m, y_m)`` and radius (m).
Circle = tuple[float, float, float]

# Rays (nearly) parallel to a segment never hit it: grazing a wall end-on is a miss.
_PARALLEL_EPS = 1e-12

_np: Any
try:
    import numpy as _np
except ImportError:  # the robot side has no numpy; the pure-Python path serves it
    _np = None


def numpy_available() -> bool:
    """True if the vectorised numpy path can be used."""
    return _np is not None


def cast_rays(
    origin_x_m: float,
    origin_y_m: float,
    yaw_rad: float,
    angles_rad: Sequence[float],
    segments: Sequence[Segment],
    circles: Sequence[Circle],
    max_range_m: float,
    *,
    use_numpy: bool | None = None,
) -> list[float]:
    """Range of each beam from the origin to the nearest segment or circle.

    Args:
        origin_x_m, origin_y_m: where the beams start (world frame, m).
        yaw_rad: heading of the sensor in the world (rad); beam ``i`` points at
            ``yaw_rad + angles_rad[i]``.
        angles_rad: beam angles relative to the sensor's heading (rad, positive to the left).
        segments: walls ``(x0_m, y0_m, x1_m, y1_m)``.
        circles: round obstacles ``(x_m, y_m, radius_m)``. A circle that contains the origin is
            ignored: it is the sensing robot's own body, which the beams leave from inside.
        max_range_m: hits farther than this are not seen (m).
        use_numpy: force (True) or forbid (False) the numpy path; default: numpy if importable.

    Returns:
        One range per beam (m); ``math.inf`` where nothing is hit within ``max_range_m``.
    """
    if use_numpy is None:
        use_numpy = _np is not None
    if use_numpy:
        if _np is None:
            raise ImportError("cast_rays(use_numpy=True) needs numpy: install the 'sim' extra")
        return _cast_numpy(
            origin_x_m, origin_y_m, yaw_rad, angles_rad, segments, circles, max_range_m
        )
    return _cast_python(origin_x_m, origin_y_m, yaw_rad, angles_rad, segments, circles, max_range_m)


def _cast_python(
    px: float,
    py: float,
    yaw_rad: float,
    angles_rad: Sequence[float],
    segments: Sequence[Segment],
    circles: Sequence[Circle],
    max_range_m: float,
) -> list[float]:
    # Per segment: offset of its start from the origin, and its direction vector.
    walls = [(x0 - px, y0 - py, x1 - x0, y1 - y0) for x0, y0, x1, y1 in segments]
    discs = []
    for cx, cy, radius in circles:
        ox, oy = px - cx, py - cy
        c_term = ox * ox + oy * oy - radius * radius
        if c_term > 0.0:
            discs.append((ox, oy, c_term))
    ranges = []
    for angle in angles_rad:
        dx = math.cos(yaw_rad + angle)
        dy = math.sin(yaw_rad + angle)
        best = math.inf
        for wx, wy, ex, ey in walls:
            denom = dx * ey - dy * ex
            if -_PARALLEL_EPS < denom < _PARALLEL_EPS:
                continue
            t = (wx * ey - wy * ex) / denom
            if t < 0.0 or t >= best:
                continue
            s = (wx * dy - wy * dx) / denom
            if 0.0 <= s <= 1.0:
                best = t
        for ox, oy, c_term in discs:
            b = dx * ox + dy * oy
            disc = b * b - c_term
            if disc < 0.0:
                continue
            t = -b - math.sqrt(disc)
            if 0.0 <= t < best:
                best = t
        ranges.append(best if best <= max_range_m else math.inf)
    return ranges


def _cast_numpy(
    px: float,
    py: float,
    yaw_rad: float,
    angles_rad: Sequence[float],
    segments: Sequence[Segment],
    circles: Sequence[Circle],
    max_range_m: float,
) -> list[float]:
    np = _np
    theta = yaw_rad + np.asarray(angles_rad, dtype=np.float64)
    dx = np.cos(theta)[:, None]
    dy = np.sin(theta)[:, None]
    best = np.full(theta.shape[0], np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        if len(segments):
            seg = np.asarray(segments, dtype=np.float64)
            wx = (seg[:, 0] - px)[None, :]
            wy = (seg[:, 1] - py)[None, :]
            ex = (seg[:, 2] - seg[:, 0])[None, :]
            ey = (seg[:, 3] - seg[:, 1])[None, :]
            denom = dx * ey - dy * ex
            t = (wx * ey - wy * ex) / denom
            s = (wx * dy - wy * dx) / denom
            hit = (np.abs(denom) >= _PARALLEL_EPS) & (t >= 0.0) & (s >= 0.0) & (s <= 1.0)
            best = np.minimum(best, np.where(hit, t, np.inf).min(axis=1))
        if len(circles):
            circ = np.asarray(circles, dtype=np.float64)
            ox = px - circ[:, 0]
            oy = py - circ[:, 1]
            c_term = ox * ox + oy * oy - circ[:, 2] ** 2
            outside = c_term > 0.0
            if outside.any():
                ox, oy, c_term = ox[outside], oy[outside], c_term[outside]
                b = dx * ox[None, :] + dy * oy[None, :]
                disc = b * b - c_term[None, :]
                t = -b - np.sqrt(disc)
                hit = (disc >= 0.0) & (t >= 0.0)
                best = np.minimum(best, np.where(hit, t, np.inf).min(axis=1))
    best[best > max_range_m] = np.inf
    return list(best.tolist())
