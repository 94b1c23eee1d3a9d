"""Follower control: predecessor history, control laws, the distance guard, the pose EKF.

Everything here is pure Python with no numpy and no I/O, so the robot agent (Raspberry Pi)
and the lockstep benchmark (laptop) step the very same classes. Typical use on a follower::

    ctrl = make_controller("default", delay_s=2.0, safety_distance_m=0.15,
                           v_max_mps=0.3, omega_max_radps=2.0, a_max_mps2=0.5)
    # every predecessor pose received, with the reference (PathPoint or None) it carried:
    ctrl.add(t_pred_s, x_m, y_m, yaw_rad, v_mps, omega_radps, reference)
    # every tick; cmd.reference goes out with this robot's own pose:
    cmd = ctrl.step(FollowerInputs(x_m, y_m, yaw_rad, v_mps, omega_radps), t_on_pred_clock_s)
"""

from convoy_runtime.engine.control.estimator import PoseEkf
from convoy_runtime.engine.control.guard import GuardLimits, GuardOutput, SafetyGuard
from convoy_runtime.engine.control.history import Coverage, HistoryLookup, PoseHistory, wrap_angle
from convoy_runtime.engine.control.laws import (
    CONTROLLER_NAMES,
    DirectLaw,
    FollowerCommand,
    FollowerController,
    FollowerInputs,
    FollowerLaw,
    LawOutput,
    PaperLaw,
    PathPoint,
    TrackingLaw,
    make_controller,
)

__all__ = [
    "CONTROLLER_NAMES",
    "Coverage",
    "DirectLaw",
    "FollowerCommand",
    "FollowerController",
    "FollowerInputs",
    "FollowerLaw",
    "GuardLimits",
    "GuardOutput",
    "HistoryLookup",
    "LawOutput",
    "PaperLaw",
    "PathPoint",
    "PoseEkf",
    "PoseHistory",
    "SafetyGuard",
    "TrackingLaw",
    "make_controller",
    "wrap_angle",
]
