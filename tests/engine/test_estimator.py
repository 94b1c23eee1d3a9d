"""Tests for the follower pose EKF."""

from __future__ import annotations

import math
import random

import pytest

from convoy_runtime.engine.control.estimator import PoseEkf

pytestmark = pytest.mark.timeout(20)


def test_predict_moves_and_grows_covariance() -> None:
    ekf = PoseEkf(x_m=0.0, y_m=0.0, yaw_rad=0.0, odom_v_sigma_frac=0.05)
    before = ekf.position_sigma_m()
    for _ in range(100):
        ekf.predict(1.0, 0.0, 0.01)
    x, y, yaw = ekf.pose
    assert x == pytest.approx(1.0) and y == pytest.approx(0.0) and yaw == 0.0
    assert ekf.position_sigma_m() > before
    cov = ekf.covariance
    assert len(cov) == 9 and cov[1] == pytest.approx(cov[3])


def test_relative_fix_corrects_a_wrong_estimate() -> None:
    rng = random.Random(1)
    ekf = PoseEkf(x_m=0.3, y_m=-0.2, yaw_rad=0.05,
                  covariance=(0.1, 0, 0, 0, 0.1, 0, 0, 0, 0.01))
    pred = (1.0, 0.0, 0.0)  # true follower pose is the origin, yaw 0
    pred_cov = (1e-6, 0, 0, 0, 1e-6, 0, 0, 0, 1e-6)
    for _ in range(50):
        ekf.update_relative(
            range_m=1.0 + rng.gauss(0, 0.01), bearing_rad=rng.gauss(0, 0.005),
            range_sigma_m=0.01, bearing_sigma_rad=0.005, predecessor_pose=pred,
            predecessor_covariance=pred_cov, relative_yaw_rad=rng.gauss(0, 0.01),
            relative_yaw_sigma_rad=0.01,
        )
    x, y, yaw = ekf.pose
    assert math.hypot(x, y) < 0.01 and abs(yaw) < 0.01


def test_predecessor_covariance_enters_the_noise() -> None:
    def after(pred_var: float) -> float:
        ekf = PoseEkf(x_m=0.0, y_m=0.0, yaw_rad=0.0, covariance=(1, 0, 0, 0, 1, 0, 0, 0, 0.1))
        ekf.update_relative(
            range_m=1.0, bearing_rad=0.0, range_sigma_m=0.01, bearing_sigma_rad=0.01,
            predecessor_pose=(1.0, 0.0, 0.0),
            predecessor_covariance=(pred_var, 0, 0, 0, pred_var, 0, 0, 0, pred_var),
        )
        return ekf.position_sigma_m()

    assert after(0.5) > 2.0 * after(1e-6)


def test_rejects_degenerate_fix() -> None:
    ekf = PoseEkf(x_m=0.0, y_m=0.0, yaw_rad=0.0)
    assert not ekf.update_relative(
        range_m=0.0, bearing_rad=0.0, range_sigma_m=0.01, bearing_sigma_rad=0.01,
        predecessor_pose=(1.0, 0.0, 0.0), predecessor_covariance=(0,) * 9,
    )
    with pytest.raises(ValueError):
        PoseEkf(x_m=0.0, y_m=0.0, yaw_rad=0.0, covariance=(1.0,))
