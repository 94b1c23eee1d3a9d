"""SE(2) pose algebra and trajectory error metrics (relative pose error, drift, ATE).

Poses are ``(x_m, y_m, yaw_rad)``; trajectories are ``(N, 3)`` float arrays of such poses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "RelativePoseError",
    "absolute_trajectory_error_m",
    "final_drift_m",
    "relative_pose_error",
    "se2_between",
    "se2_compose",
    "se2_inverse",
    "travelled_distance_m",
    "wrap_angle_rad",
]

FloatArray = NDArray[np.float64]


def wrap_angle_rad(angle_rad: ArrayLike) -> FloatArray:
    """Wrap angles (radians) to [-π, π)."""
    a = np.asarray(angle_rad, dtype=np.float64)
    return np.asarray((a + np.pi) % (2.0 * np.pi) - np.pi)


def se2_compose(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """Return ``a ∘ b`` (b expressed in a's frame); broadcasts over leading axes."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    return np.stack([x, y, wrap_angle_rad(a[..., 2] + b[..., 2])], axis=-1)


def se2_inverse(a: ArrayLike) -> FloatArray:
    """Return ``a⁻¹``; broadcasts over leading axes."""
    a = np.asarray(a, dtype=np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = -(c * a[..., 0] + s * a[..., 1])
    y = -(-s * a[..., 0] + c * a[..., 1])
    return np.stack([x, y, wrap_angle_rad(-a[..., 2])], axis=-1)


def se2_between(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """Return ``a⁻¹ ∘ b``: the motion from a to b, in a's frame."""
    return se2_compose(se2_inverse(a), b)


def travelled_distance_m(poses: ArrayLike) -> FloatArray:
    """Cumulative path length (metres) at each pose, starting at 0."""
    p = np.asarray(poses, dtype=np.float64)
    steps = np.hypot(np.diff(p[:, 0]), np.diff(p[:, 1]))
    return np.concatenate([[0.0], np.cumsum(steps)])


@dataclass(frozen=True, slots=True)
class RelativePoseError:
    """Mean relative pose error over pose pairs a fixed travelled distance apart.

    Attributes:
        delta_m: the travelled distance between the poses of each pair (on the reference).
        trans_m: mean translational error of the relative motion, metres.
        rot_rad: mean absolute rotational error of the relative motion, radians.
        pairs: number of pose pairs averaged (0 if the trajectory is shorter than delta_m).
    """

    delta_m: float
    trans_m: float
    rot_rad: float
    pairs: int


def relative_pose_error(
    estimate: ArrayLike, reference: ArrayLike, *, delta_m: float
) -> RelativePoseError:
    """Relative pose error between pose pairs ``delta_m`` of reference travel apart.

    For every pose i, j is the first pose at least ``delta_m`` further along the reference
    path; the error is ``(ref_i⁻¹ ref_j)⁻¹ (est_i⁻¹ est_j)``. Returns NaN means with
    ``pairs == 0`` if no pair exists.
    """
    est = np.asarray(estimate, dtype=np.float64)
    ref = np.asarray(reference, dtype=np.float64)
    if est.shape != ref.shape or est.ndim != 2 or est.shape[1] != 3:
        raise ValueError(f"need two (N, 3) trajectories, got {est.shape} and {ref.shape}")
    dist = travelled_distance_m(ref)
    j = np.searchsorted(dist, dist + delta_m, side="left")
    i = np.flatnonzero(j < len(ref))
    if i.size == 0:
        return RelativePoseError(
            delta_m=delta_m, trans_m=float("nan"), rot_rad=float("nan"), pairs=0
        )
    j = j[i]
    err = se2_between(se2_between(ref[i], ref[j]), se2_between(est[i], est[j]))
    return RelativePoseError(
        delta_m=delta_m,
        trans_m=float(np.mean(np.hypot(err[:, 0], err[:, 1]))),
        rot_rad=float(np.mean(np.abs(err[:, 2]))),
        pairs=int(i.size),
    )


def final_drift_m(estimate: ArrayLike, reference: ArrayLike) -> float:
    """Distance (metres) between the last estimated and the last reference position."""
    est = np.asarray(estimate, dtype=np.float64)
    ref = np.asarray(reference, dtype=np.float64)
    return float(np.hypot(*(est[-1, :2] - ref[-1, :2])))


def absolute_trajectory_error_m(
    estimate: ArrayLike, reference: ArrayLike, *, align: bool = True
) -> float:
    """Root-mean-square position error (metres) of the estimate against the reference.

    With ``align`` the estimate is first moved by the least-squares rigid SE(2) transform
    (no scale) that best fits it onto the reference, as ATE is usually reported.
    """
    est = np.asarray(estimate, dtype=np.float64)[:, :2]
    ref = np.asarray(reference, dtype=np.float64)[:, :2]
    if align and len(est) >= 2:
        mu_e, mu_r = est.mean(axis=0), ref.mean(axis=0)
        h = (est - mu_e).T @ (ref - mu_r)
        u, _, vt = np.linalg.svd(h)
        d = np.sign(np.linalg.det(vt.T @ u.T))
        rot = vt.T @ np.diag([1.0, d]) @ u.T
        est = (rot @ (est - mu_e).T).T + mu_r
    return float(np.sqrt(np.mean(np.sum((est - ref) ** 2, axis=1))))
