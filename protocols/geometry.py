"""Planar rigid motions (SE(2)) and angle wrapping: the one copy every layer uses; no numpy.

A pose is ``(x_m, y_m, yaw_rad)``: a frame placed at ``(x, y)`` in the outer frame, turned by
``yaw`` counter-clockwise. Angles are wrapped to **(-π, π]**, the interval ``math.atan2``
returns, so ``wrap_angle(math.pi) == math.pi`` and ``wrap_angle(-math.pi) == math.pi``.

``compose(a, b)`` is ``a ∘ b``: the pose ``b``, given in ``a``'s frame, expressed in the outer
frame. ``inverse(a)`` undoes ``a``; ``relative(a, b) = inverse(a) ∘ b`` is ``b`` seen from ``a``.
"""

from __future__ import annotations

import math

__all__ = ["Pose", "compose", "inverse", "relative", "wrap_angle"]

Pose = tuple[float, float, float]
"""``(x_m, y_m, yaw_rad)``."""


def wrap_angle(angle_rad: float) -> float:
    """``angle_rad`` wrapped to (-π, π]; NaN for a non-finite angle (it has no direction)."""
    if not math.isfinite(angle_rad):
        return math.nan
    wrapped = math.remainder(angle_rad, math.tau)
    return math.pi if wrapped == -math.pi else wrapped


def compose(a: Pose, b: Pose) -> Pose:
    """``a ∘ b``: the pose ``b`` (in ``a``'s frame) in ``a``'s outer frame."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return (a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], wrap_angle(a[2] + b[2]))


def inverse(a: Pose) -> Pose:
    """The pose that undoes ``a``: ``compose(a, inverse(a))`` is the identity."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return (-c * a[0] - s * a[1], s * a[0] - c * a[1], wrap_angle(-a[2]))


def relative(a: Pose, b: Pose) -> Pose:
    """``b`` seen from ``a``: ``inverse(a) ∘ b``, so ``compose(a, relative(a, b)) == b``."""
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return (c * dx + s * dy, -s * dx + c * dy, wrap_angle(b[2] - a[2]))
