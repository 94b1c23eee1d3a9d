"""The loop-closing back end: pose graph, loop closures, correction limiter, log benchmark."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from convoy_runtime.cli.main import app
from convoy_runtime.tools.bench.mapper import (
    OdometryNoise,
    noisy_odometry,
    run_mapper_bench_log,
)
from offboard.mapper import Mapper, MapperConfig, MapperError, scan_to_points_xy
from offboard.metrics import absolute_trajectory_error_m, relative_pose_error, se2_between
from offboard.pose_graph import CorrectionLimiter, PoseGraphConfig, PoseGraphMapper
from offboard.service import MappingCore
from protocols.messages import LaserScan, Pose2D
from tests.offboard.test_mapper import _ray_cast, _trajectory

pytestmark = pytest.mark.timeout(300)

NOISY_HEADING = OdometryNoise(heading_sigma_rad=0.02, heading_scale_sigma=0.1)
"""Odometry whose heading drifts enough for loop closures to matter."""

_HERE = Path(__file__).resolve()
_DATASETS = next((p for p in (_HERE.parents[3] / "shared" / "datasets",
                              _HERE.parents[4] / "shared" / "datasets") if p.is_dir()), None)


def _two_laps(n_per_lap: int = 160) -> np.ndarray:
    lap = _trajectory(n_per_lap)
    return np.vstack([lap, lap[1:], lap[1 : n_per_lap // 4]])


def _run(mapper: Mapper | PoseGraphMapper, truth: np.ndarray, odom: np.ndarray
         ) -> tuple[np.ndarray, list[int], np.ndarray]:
    rng = np.random.default_rng(11)
    angles = np.linspace(-2 * math.pi / 3, 2 * math.pi / 3, 341)
    online, keyframe_of, front = [], [], []
    for k, pose in enumerate(truth):
        ranges = _ray_cast(pose, angles, 5.6) + rng.normal(0.0, 0.01, len(angles))
        pts = scan_to_points_xy(ranges, angles, min_range_m=0.02, max_range_m=5.6)
        result = mapper.process(pts, odom[k], 0.1 * k)
        online.append(result.pose_xyyaw)
        if isinstance(mapper, PoseGraphMapper):
            keyframe_of.append(len(mapper.keyframes) - 1)
            front.append(mapper.front.pose_xyyaw)
    return np.asarray(online), keyframe_of, np.asarray(front)


def test_second_lap_closes_loops_that_match_the_truth() -> None:
    truth = _two_laps()
    # Odometry worse than the default noise, so the front end drifts measurably.
    odom = noisy_odometry(truth, seed=5, noise=NOISY_HEADING)
    graph = PoseGraphMapper(MapperConfig(), PoseGraphConfig(loop_min_travel_m=6.0))
    _, keyframe_of, front = _run(graph, truth, odom)
    loops = graph.closures()
    assert loops.accepted >= 3
    assert loops.found == loops.accepted + loops.rejected
    # Accepted closures agree with the truth: most within a few centimetres; the rest
    # (a slip of the registration check) are what the Cauchy kernel is for.
    errors = []
    for j, k, rel in graph.loops:
        sj, sk = graph.keyframes[j].scan_index, graph.keyframes[k].scan_index
        err = se2_between(se2_between(truth[sj], truth[sk]), rel)
        errors.append((math.hypot(err[0], err[1]), abs(err[2])))
    e = np.asarray(errors)
    assert float(np.median(e[:, 0])) < 0.03 and float(np.median(e[:, 1])) < 0.01
    assert float(np.mean((e[:, 0] > 0.1) | (e[:, 1] > 0.03))) <= 0.2
    final = np.array([graph.scan_pose(keyframe_of[k], front[k]) for k in range(len(truth))])
    # Locally never worse than the odometry it was given, globally on the truth.
    assert (relative_pose_error(final, truth, delta_m=1.0).trans_m
            <= relative_pose_error(odom, truth, delta_m=1.0).trans_m)
    assert absolute_trajectory_error_m(final, truth) < 0.05


def test_scans_between_keyframes_are_bridged_by_the_odometry() -> None:
    # Dense scans (~5 cm apart), keyframes 0.4 m apart: the scans between keyframes are placed
    # by the odometry from their keyframe, the miss at the next one spread along the way.
    truth = _trajectory(160)
    odom = noisy_odometry(truth, seed=4, noise=OdometryNoise(
        forward_scale_sigma=0.01, lateral_sigma_frac=0.005, lateral_sigma_m=0.0005,
        heading_scale_sigma=0.01, heading_sigma_rad=0.001))
    graph = PoseGraphMapper(MapperConfig(), PoseGraphConfig(loop_closure=False,
                                                            keyframe_distance_m=0.4))
    _, keyframe_of, front = _run(graph, truth, odom)
    assert len(graph.keyframes) < len(truth) // 4
    bridged = graph.bridged_scan_poses(keyframe_of, odom)
    on_front = np.array([graph.scan_pose(keyframe_of[k], front[k]) for k in range(len(truth))])
    # A keyframe's scan sits on its optimised pose.
    kscans = [kf.scan_index for kf in graph.keyframes]
    assert np.allclose(bridged[kscans], graph.keyframe_poses())
    # The scan before a keyframe meets it: the bridge has no jump at the keyframes.
    gaps = np.hypot(*np.diff(bridged[:, :2], axis=0).T)
    true_gaps = np.hypot(*np.diff(truth[:, :2], axis=0).T)
    assert float(np.max(np.abs(gaps - true_gaps))) < 0.02
    # Between keyframes the (good) odometry beats the front end's scan-to-map jitter.
    assert (relative_pose_error(bridged, truth, delta_m=0.2).trans_m
            < relative_pose_error(on_front, truth, delta_m=0.2).trans_m)
    with pytest.raises(MapperError, match="one keyframe index"):
        graph.bridged_scan_poses(keyframe_of[:-1], odom)


def test_without_loop_closure_no_loop_is_searched() -> None:
    truth = _two_laps(150)[:330]
    odom = noisy_odometry(truth, seed=1)
    graph = PoseGraphMapper(MapperConfig(), PoseGraphConfig(loop_closure=False,
                                                            loop_min_travel_m=6.0))
    _run(graph, truth, odom)
    assert graph.closures().found == 0 and not graph.loops
    assert len(graph.keyframes) > 20


def test_a_wrong_loop_edge_is_down_weighted_by_the_kernel() -> None:
    truth = _two_laps(150)
    odom = noisy_odometry(truth, seed=2)
    graph = PoseGraphMapper(MapperConfig(), PoseGraphConfig(loop_closure=False))
    _run(graph, truth, odom)
    before = graph.keyframe_poses()
    gt = graph._gt
    cfg = graph.graph_config
    factors = gt.NonlinearFactorGraph()
    noise = gt.noiseModel.Robust.Create(
        gt.noiseModel.mEstimator.Cauchy.Create(cfg.loop_cauchy),
        gt.noiseModel.Diagonal.Sigmas(np.array([cfg.loop_sigma_xy_m, cfg.loop_sigma_xy_m,
                                                cfg.loop_sigma_yaw_rad])))
    # A "closure" claiming the last keyframe sits 2 m from the first one's true relative pose.
    last = len(graph.keyframes) - 1
    true_rel = se2_between(before[0], before[last])
    factors.add(gt.BetweenFactorPose2(0, last, gt.Pose2(true_rel[0] + 2.0, true_rel[1],
                                                        true_rel[2]), noise))
    graph._isam.update(factors, gt.Values())
    graph._isam.update()
    graph._read_all()
    moved = np.hypot(*(graph.keyframe_poses()[:, :2] - before[:, :2]).T)
    assert moved.max() < 0.3  # a 2 m lie moves the map by a fraction of it


def test_correction_limiter_glides_to_a_jump() -> None:
    limiter = CorrectionLimiter(max_speed_mps=0.1, max_yaw_rate_radps=0.1)
    assert limiter.step((0.0, 0.0, 0.0), 0.0) == (0.0, 0.0, 0.0)
    out = [limiter.step((0.5, 0.0, 0.2), 0.1 * k) for k in range(1, 80)]
    steps = np.hypot(*np.diff(np.array([(0.0, 0.0)] + [o[:2] for o in out]), axis=0).T)
    assert steps.max() <= 0.01 + 1e-12  # 0.1 m/s at 10 Hz
    assert abs(np.diff([0.0] + [o[2] for o in out])).max() <= 0.01 + 1e-12
    assert out[-1] == pytest.approx((0.5, 0.0, 0.2))
    with pytest.raises(MapperError, match="positive"):
        CorrectionLimiter(max_speed_mps=0.0)


@pytest.mark.slow
def test_mapping_core_rebuilds_the_grid_after_a_closure() -> None:
    truth = _two_laps()
    odom = noisy_odometry(truth, seed=5, noise=NOISY_HEADING)
    core = MappingCore(loop_closure=True, rebuild_period_s=5.0, sensor_mount_x_m=0.0)
    assert isinstance(core.mapper, PoseGraphMapper)
    core.mapper.graph_config = PoseGraphConfig(loop_min_travel_m=6.0)
    angles = np.linspace(-2 * math.pi / 3, 2 * math.pi / 3, 341)
    published = []
    for k, pose in enumerate(truth):
        ranges = np.nan_to_num(_ray_cast(pose, angles, 5.6), posinf=0.0)
        scan = LaserScan(angle_min_rad=float(angles[0]),
                         angle_increment_rad=float(angles[1] - angles[0]), range_min_m=0.02,
                         range_max_m=5.6, ranges_m=tuple(float(r) for r in ranges),
                         odom_pose=Pose2D(x_m=odom[k, 0], y_m=odom[k, 1], yaw_rad=odom[k, 2]),
                         stamp_ns=int(k * 1e8))
        published.append(core.process(scan).map_to_odom_xyyaw)
    assert core.mapper.closures().accepted >= 1 and core.rebuilds >= 1
    # The published correction never jumps more than its limit allows per scan.
    steps = np.hypot(*np.diff(np.asarray(published)[:, :2], axis=0).T)
    assert steps.max() <= 0.1 * 0.1 + 1e-9
    # The rebuilt grid still measures the room's width (8 m) to 1 %.
    width = core.grid.measure_distance_m((-0.5, 1.0), (8.5, 1.0))
    assert width is not None and width == pytest.approx(8.0, rel=0.01)


@pytest.mark.slow
@pytest.mark.skipif(_DATASETS is None, reason="shared datasets not present")
def test_seattle_log_loops_beat_the_front_end_alone() -> None:
    assert _DATASETS is not None
    log = _DATASETS / "seattle-corrected.log.gz"
    with_loops = run_mapper_bench_log(log)
    alone = run_mapper_bench_log(log, loop_closure=False)
    assert with_loops["loops_accepted"] > 0  # type: ignore[operator]
    assert (with_loops["loops_found"]
            == with_loops["loops_accepted"] + with_loops["loops_rejected"])  # type: ignore[operator]
    assert with_loops["ate_m"] < alone["ate_m"]  # type: ignore[operator]
    assert with_loops["rpe_trans_1m_m"] <= alone["rpe_trans_1m_m"]  # type: ignore[operator]
    assert "loops_found" not in alone and alone["ate_m"] > 0  # type: ignore[operator]


@pytest.mark.skipif(_DATASETS is None, reason="shared datasets not present")
def test_bench_all_prints_one_row_per_log(tmp_path: Path) -> None:
    assert _DATASETS is not None
    for name in ("seattle", "orebro"):
        (tmp_path / f"{name}.log.gz").symlink_to(_DATASETS / f"{name}-corrected.log.gz")
    (tmp_path / "notes.txt").write_text("not a log")
    runner = CliRunner()
    result = runner.invoke(app, ["bench", "mapper", "--all", str(tmp_path), "--max-scans", "40"],
                           env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    assert "seattle" in result.output and "orebro" in result.output
    assert "notes" not in result.output
    empty = tmp_path / "empty"
    empty.mkdir()
    bad = runner.invoke(app, ["bench", "mapper", "--all", str(empty)])
    assert bad.exit_code == 3 and "no *.log" in bad.output
