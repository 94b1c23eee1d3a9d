"""Tests for the kiss-icp mapper, on a synthetic room and on a slice of a real log."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from convoy_runtime.tools.bench.mapper import (
    OdometryNoise,
    noisy_odometry,
    run_mapper_bench_log,
)
from offboard.grid import GridMap
from offboard.mapper import Mapper, MapperConfig, MapperError, scan_to_points_xy
from offboard.metrics import (
    absolute_trajectory_error_m,
    relative_pose_error,
    se2_between,
    se2_compose,
    se2_inverse,
)

pytestmark = pytest.mark.timeout(60)

# Room 8 m × 6 m with two boxes and a pillar, as wall segments (x0, y0, x1, y1).
WALLS = np.array(
    [
        (0, 0, 8, 0),
        (8, 0, 8, 6),
        (8, 6, 0, 6),
        (0, 6, 0, 0),
        (2, 2, 3, 2),
        (3, 2, 3, 2.6),
        (3, 2.6, 2, 2.6),
        (2, 2.6, 2, 2),
        (5.5, 3.5, 6.3, 3.5),
        (6.3, 3.5, 6.3, 4.5),
        (6.3, 4.5, 5.5, 4.5),
        (5.5, 4.5, 5.5, 3.5),
        (4.0, 4.8, 4.3, 5.1),
    ],
    dtype=np.float64,
)


def _ray_cast(pose: np.ndarray, angles: np.ndarray, max_range_m: float) -> np.ndarray:
    world = pose[2] + angles
    d = np.stack([np.cos(world), np.sin(world)], axis=-1)  # (B, 2)
    p0, p1 = WALLS[:, :2], WALLS[:, 2:]
    e = p1 - p0  # (W, 2)
    # Solve pose + t d = p0 + u e for every beam × wall.
    denom = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]
    w = p0[None, :, :] - pose[None, None, :2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[..., 0] * e[None, :, 1] - w[..., 1] * e[None, :, 0]) / denom
        u = (w[..., 0] * d[:, None, 1] - w[..., 1] * d[:, None, 0]) / denom
    ok = (np.abs(denom) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1)
    t = np.where(ok, t, np.inf).min(axis=1)
    return np.where(t < max_range_m, t, np.inf)


def _trajectory(n: int) -> np.ndarray:
    """A loop round the room's middle, ~5 cm per step."""
    s = np.linspace(0.0, 2.0 * math.pi, n)
    x = 4.0 + 2.6 * np.cos(s)
    y = 3.0 + 1.6 * np.sin(s)
    yaw = np.arctan2(np.gradient(y), np.gradient(x))
    return np.stack([x, y, yaw], axis=-1)


@pytest.mark.timeout(60)
def test_mapper_beats_odometry_in_a_synthetic_room() -> None:
    rng = np.random.default_rng(7)
    truth = _trajectory(260)
    odom = noisy_odometry(truth, seed=3, noise=OdometryNoise(heading_sigma_rad=0.01,
                                                             forward_scale_sigma=0.05))
    angles = np.linspace(-2 * math.pi / 3, 2 * math.pi / 3, 682)
    mapper = Mapper(MapperConfig())
    grid = GridMap(resolution_m=0.05, center_xy_m=(4.0, 3.0))
    estimate = []
    for k, pose in enumerate(truth):
        ranges = _ray_cast(pose, angles, 5.6) + rng.normal(0.0, 0.01, len(angles))
        pts = scan_to_points_xy(ranges, angles, min_range_m=0.02, max_range_m=5.6)
        result = mapper.process(pts, odom[k], float(k) * 0.1)
        estimate.append(result.pose_xyyaw)
        # The correction maps odometry onto the map pose.
        assert np.allclose(se2_compose(result.map_to_odom_xyyaw, odom[k]), result.pose_xyyaw)
        grid.integrate_ranges(result.pose_xyyaw, ranges, angles, max_range_m=5.6)
    est = np.array(estimate)
    ate_map = absolute_trajectory_error_m(est, truth, align=False)
    ate_odom = absolute_trajectory_error_m(odom, truth, align=False)
    assert ate_map < 0.5 * ate_odom
    assert ate_map < 0.05
    assert (
        relative_pose_error(est, truth, delta_m=1.0).trans_m
        < relative_pose_error(odom, truth, delta_m=1.0).trans_m
    )
    # The map measures the room's width (8 m, inner faces) to within 1 %.
    width = grid.measure_distance_m((-0.5, 1.0), (8.5, 1.0))
    assert width is not None and width == pytest.approx(8.0, rel=0.01)


def test_map_frame_starts_at_first_odometry_pose_and_stays_planar() -> None:
    mapper = Mapper(MapperConfig())
    angles = np.linspace(-2 * math.pi / 3, 2 * math.pi / 3, 682)
    pose0 = np.array([4.0, 3.0, 0.3])
    pts = scan_to_points_xy(_ray_cast(pose0, angles, 5.6), angles, max_range_m=5.6)
    first = mapper.process(pts, (1.0, 2.0, 0.3), 0.0)
    assert first.pose_xyyaw == pytest.approx((1.0, 2.0, 0.3))
    assert first.map_to_odom_xyyaw == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
    assert not first.registered
    # Same place, odometry claims 10 cm and 0.05 rad of motion: the scan says none.
    second = mapper.process(pts, (1.1, 2.0, 0.35), 0.1)
    assert second.registered
    assert second.pose_xyyaw == pytest.approx((1.0, 2.0, 0.3), abs=0.01)
    inv = se2_inverse(second.map_to_odom_xyyaw)
    assert np.allclose(se2_compose(inv, second.pose_xyyaw), (1.1, 2.0, 0.35))
    assert mapper.map_points_xy().shape[1] == 2


def test_too_few_points_falls_back_to_odometry() -> None:
    mapper = Mapper(MapperConfig())
    mapper.process(np.zeros((0, 2)), (0.0, 0.0, 0.0), 0.0)
    result = mapper.process(np.array([[1.0, 0.0]]), (0.2, 0.0, 0.1), 0.1)
    assert not result.registered
    assert result.pose_xyyaw == pytest.approx((0.2, 0.0, 0.1))


def test_rejects_bad_input() -> None:
    mapper = Mapper()
    with pytest.raises(MapperError):
        mapper.process(np.zeros((5, 3)), (0.0, 0.0, 0.0), 0.0)
    with pytest.raises(MapperError):
        mapper.process(np.zeros((5, 2)), (0.0, math.inf, 0.0), 0.0)


def test_noisy_odometry_is_seeded_and_exact_without_noise() -> None:
    truth = _trajectory(50)
    a = noisy_odometry(truth, seed=1)
    assert np.array_equal(a, noisy_odometry(truth, seed=1))
    assert not np.array_equal(a, noisy_odometry(truth, seed=2))
    clean = noisy_odometry(truth, noise=OdometryNoise(0, 0, 0, 0, 0))
    assert np.allclose(se2_between(clean[0], clean[-1]), se2_between(truth[0], truth[-1]))


DATASET = Path(__file__).resolve().parents[3] / "shared" / "datasets" / "intel-corrected.log.gz"


@pytest.mark.skipif(not DATASET.exists(), reason="shared dataset not present")
def test_intel_log_slice_beats_odometry() -> None:
    calls: list[tuple[int, int]] = []
    figures = run_mapper_bench_log(
        DATASET, max_scans=200, progress=lambda d, n: calls.append((d, n))
    )
    assert figures["scans"] == 200
    assert calls[-1] == (200, 200)
    assert figures["rpe_trans_5m_m"] < figures["odom_rpe_trans_5m_m"]
    assert figures["drift_m"] < figures["odom_drift_m"]
    assert figures["scans_per_s"] > 0  # the rate itself: `convoy bench mapper`


KISS_PRIVATE = ("kiss_icp.pybind", "kiss_icp_pybind", "_VoxelHashMap", "_Registration",
                "_AdaptiveThreshold", "_voxel_down_sample", "_Vector3dVector")


def test_offboard_uses_only_kiss_icps_public_python_api() -> None:
    """kiss-icp's pybind symbols are private and change between releases; the mapper goes
    through kiss_icp.mapping, .registration, .threshold and .voxelization (tested on 1.0.0
    and 1.3.0, the range pyproject.toml allows)."""
    repo = Path(__file__).resolve().parents[2]
    used = [(p.name, name) for p in sorted((repo / "offboard").glob("*.py"))
            for name in KISS_PRIVATE if name in p.read_text()]
    assert not used
