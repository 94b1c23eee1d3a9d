"""2D scan-to-map registration with kiss-icp, seeded with wheel odometry.

Scans become points with z = 0 and are registered against kiss-icp's voxel-hash local map
with its point-to-point ICP and adaptive threshold. The prediction for each scan is the
previous estimate composed with the odometry increment since the previous scan (not
kiss-icp's constant-velocity model), and every result is projected back to SE(2) so the
planar pose never tilts. Registration runs coarse then fine: kiss-icp looks for
correspondences only in the voxels next to a point, so a coarse map catches odometry errors
of tens of centimetres and the fine map then gives centimetre accuracy.

The core is pure: no threads, no I/O. A service feeds it and publishes what it returns.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field

from offboard.metrics import se2_between, se2_compose, se2_inverse, wrap_angle_rad
from protocols.errors import ConvoyError

__all__ = ["Mapper", "MapperConfig", "MapperError", "MapperResult", "scan_to_points_xy"]

FloatArray = NDArray[np.float64]


class MapperError(ConvoyError):
    """The mapper was given input it cannot use (wrong shape, non-finite pose) or lacks kiss-icp."""


class MapperConfig(BaseModel):
    """Mapper parameters; defaults suit a Hokuyo URG-04LX (5.6 m, 0.35° beams) indoors.

    Use :meth:`for_max_range` for other sensors: voxel sizes and thresholds scale with range.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    max_range_m: float = Field(default=5.6, gt=0.0, description="points farther are dropped")
    min_range_m: float = Field(default=0.02, ge=0.0, description="points nearer are dropped")
    voxel_size_m: float = Field(default=0.05, gt=0.0, description="fine map voxel edge")
    source_voxel_factor: float = Field(
        default=1.5, gt=0.0, description="scan points registered: one per (factor x voxel) cell"
    )
    coarse_voxel_size_m: float | None = Field(
        default=0.3,
        gt=0.0,
        description="coarse map voxel edge; None registers on the fine map only",
    )
    local_map_radius_m: float | None = Field(
        default=None,
        gt=0.0,
        description="map points farther from the robot are forgotten; None = 2 x range",
    )
    max_points_per_voxel: int = Field(default=20, ge=1)
    initial_threshold_m: float = Field(
        default=0.3, gt=0.0, description="correspondence threshold before motion statistics exist"
    )
    min_motion_m: float = Field(
        default=0.01, ge=0.0, description="prediction errors below this do not update the threshold"
    )
    fixed_threshold_m: float | None = Field(
        default=None,
        gt=0.0,
        description="fine correspondence threshold; None = kiss-icp's adaptive one",
    )
    threshold_range_m: float | None = Field(
        default=None,
        gt=0.0,
        description="range the adaptive threshold turns rotation errors into metres at; "
        "None = max_range_m",
    )
    kernel_factor: float = Field(
        default=1.0 / 3.0, gt=0.0, description="robust kernel scale = factor x threshold"
    )
    max_iterations: int = Field(default=100, ge=1)
    convergence: float = Field(default=1e-4, gt=0.0)
    max_threads: int = Field(default=1, ge=0, description="ICP threads; 0 = all cores")
    min_points: int = Field(default=20, ge=3, description="fewer points: trust odometry, skip ICP")

    @classmethod
    def for_max_range(cls, max_range_m: float, **overrides: object) -> MapperConfig:
        """A config for a sensor of ``max_range_m`` (metres), other fields scaled from URG's."""
        scale = max(1.0, max_range_m / 5.6) ** 0.5
        values: dict[str, object] = {
            "max_range_m": max_range_m,
            "voxel_size_m": 0.05 * scale,
            "coarse_voxel_size_m": 0.3 * scale,
            "initial_threshold_m": 0.3 * scale,
        }
        values.update(overrides)
        return cls.model_validate(values)


@dataclass(frozen=True, slots=True)
class MapperResult:
    """What one call to :meth:`Mapper.process` found.

    Attributes:
        stamp_s: the scan's stamp, seconds.
        pose_xyyaw: the robot's pose in the map frame (x_m, y_m, yaw_rad).
        map_to_odom_xyyaw: the correction such that ``pose = map_to_odom ∘ odom_pose``.
        registered: False if the scan had too few points and the pose is odometry only.
        points_used: number of (downsampled) scan points registered.
        threshold_m: the fine correspondence threshold used.
        correction_m: how far the registration moved the odometry prediction, metres.
    """

    stamp_s: float
    pose_xyyaw: tuple[float, float, float]
    map_to_odom_xyyaw: tuple[float, float, float]
    registered: bool
    points_used: int
    threshold_m: float
    correction_m: float


def scan_to_points_xy(
    ranges_m: ArrayLike,
    angles_rad: ArrayLike,
    *,
    min_range_m: float = 0.0,
    max_range_m: float = math.inf,
) -> FloatArray:
    """Polar scan → ``(N, 2)`` points in the sensor frame, keeping ranges in [min, max)."""
    r = np.asarray(ranges_m, dtype=np.float64)
    a = np.asarray(angles_rad, dtype=np.float64)
    keep = np.isfinite(r) & (r >= min_range_m) & (r < max_range_m)
    return np.column_stack([r[keep] * np.cos(a[keep]), r[keep] * np.sin(a[keep])])


def _to_matrix(pose: FloatArray) -> FloatArray:
    c, s = math.cos(pose[2]), math.sin(pose[2])
    m = np.eye(4)
    m[0, 0], m[0, 1], m[1, 0], m[1, 1] = c, -s, s, c
    m[0, 3], m[1, 3] = pose[0], pose[1]
    return m


def _to_se2(m: FloatArray) -> FloatArray:
    # Drop z, roll and pitch: the points are planar, so any tilt ICP finds is noise.
    return np.array([m[0, 3], m[1, 3], math.atan2(m[1, 0], m[0, 0])])


class Mapper:
    """Scan-to-map registration of planar scans seeded with wheel odometry.

    The map frame coincides with the odometry frame at the first scan, unless :meth:`seed`
    started it in a kept map. Not thread-safe: call :meth:`process` from one worker.
    """

    def __init__(self, config: MapperConfig | None = None) -> None:
        try:
            from kiss_icp.config import KISSConfig
            from kiss_icp.mapping import VoxelHashMap
            from kiss_icp.registration import Registration
            from kiss_icp.threshold import AdaptiveThreshold
            from kiss_icp.voxelization import voxel_down_sample
        except ImportError as exc:
            raise MapperError(
                "the mapper needs kiss-icp: pip install 'convoy-runtime[offboard]'"
            ) from exc
        self.config = config or MapperConfig()
        cfg = self.config
        self._voxel_map = VoxelHashMap
        self._thin = voxel_down_sample
        radius_m = cfg.local_map_radius_m or 2.0 * cfg.max_range_m
        self._fine_map = VoxelHashMap(cfg.voxel_size_m, radius_m, cfg.max_points_per_voxel)
        self._coarse_map = (
            VoxelHashMap(cfg.coarse_voxel_size_m, radius_m, cfg.max_points_per_voxel)
            if cfg.coarse_voxel_size_m is not None
            else None
        )
        self._icp = Registration(cfg.max_iterations, cfg.convergence, cfg.max_threads)
        kiss_cfg = KISSConfig()
        kiss_cfg.data.max_range = cfg.threshold_range_m or cfg.max_range_m
        kiss_cfg.adaptive_threshold.initial_threshold = cfg.initial_threshold_m
        kiss_cfg.adaptive_threshold.min_motion_th = cfg.min_motion_m
        self._threshold = AdaptiveThreshold(kiss_cfg)
        self._last_pose: FloatArray | None = None
        self._last_odom: FloatArray | None = None
        self._start_pose: FloatArray | None = None
        self.frozen = False
        """True: scans are registered against the seeded map only, which never changes."""
        self.scans_processed = 0

    def seed(self, map_points_xy: ArrayLike, start_pose_xyyaw: ArrayLike, *,
             frozen: bool = False) -> None:
        """Start in an existing map instead of an empty one (call before the first scan).

        Args:
            map_points_xy: ``(N, 2)`` points of the map, map frame (metres).
            start_pose_xyyaw: the robot's map-frame pose at the first scan (the first scan
                is registered from there, so this need only be close).
            frozen: register every scan against these points only and never add to them
                (localisation in a kept map); False keeps mapping from them.

        Raises:
            MapperError: after the first scan, or non-finite input.
        """
        if self._last_pose is not None:
            raise MapperError("seed the mapper before its first scan")
        pts = np.asarray(map_points_xy, dtype=np.float64)
        start = np.asarray(start_pose_xyyaw, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2 or not np.all(np.isfinite(pts)):
            raise MapperError(f"map points must be finite (N, 2), got shape {pts.shape}")
        if start.shape != (3,) or not np.all(np.isfinite(start)):
            raise MapperError(f"start pose must be 3 finite numbers, got {start!r}")
        cfg = self.config
        if frozen:
            # Nothing is ever forgotten: the whole map stays the registration target.
            self._fine_map = self._voxel_map(cfg.voxel_size_m, 1e9, cfg.max_points_per_voxel)
            if cfg.coarse_voxel_size_m is not None:
                self._coarse_map = self._voxel_map(cfg.coarse_voxel_size_m, 1e9,
                                                   cfg.max_points_per_voxel)
        # kiss-icp forgets points far from the pose an update is made at: add the map as
        # seen from the start pose, so what is kept is the map around the robot.
        local = se2_compose(se2_inverse(start), np.column_stack([pts, np.zeros(len(pts))]))
        pts3 = np.zeros((len(pts), 3))
        pts3[:, :2] = local[:, :2]
        pose_m = _to_matrix(start)
        if len(pts3):
            self._fine_map.update(self._downsample(pts3, 0.5 * cfg.voxel_size_m), pose_m)
            if self._coarse_map is not None and cfg.coarse_voxel_size_m is not None:
                self._coarse_map.update(self._downsample(pts3, 0.5 * cfg.coarse_voxel_size_m),
                                        pose_m)
        self._start_pose = start.copy()
        self.frozen = frozen

    @property
    def pose_xyyaw(self) -> tuple[float, float, float] | None:
        """The latest map-frame pose, or None before the first scan."""
        if self._last_pose is None:
            return None
        x, y, yaw = self._last_pose
        return (float(x), float(y), float(yaw))

    def map_points_xy(self) -> FloatArray:
        """The fine local map's points, ``(N, 2)`` in the map frame (metres)."""
        pts = self._fine_map.point_cloud()
        return pts[:, :2] if pts.size else np.zeros((0, 2))

    def _downsample(self, points: FloatArray, voxel_m: float) -> FloatArray:
        return np.asarray(self._thin(points, voxel_m))

    def downsample(self, points: FloatArray, voxel_m: float) -> FloatArray:
        """``(N, 3)`` points thinned to one per ``voxel_m`` voxel (kiss-icp's voxel grid)."""
        return self._downsample(np.asarray(points, dtype=np.float64), voxel_m)

    def align_to_points(self, source: FloatArray, target: FloatArray, guess: FloatArray, *,
                        voxel_m: float, threshold_m: float) -> FloatArray:
        """Register ``source`` (``(N, 3)``, its own frame) onto ``target`` (``(M, 3)``, the
        reference frame) from ``guess`` (x, y, yaw) with this mapper's ICP, both thinned to
        ``voxel_m``; returns the registered (x, y, yaw). ``threshold_m`` sets the
        correspondence distance and the robust kernel, as in :meth:`process`."""
        vmap = self._voxel_map(voxel_m, 1e6, self.config.max_points_per_voxel)
        vmap.update(np.asarray(target, dtype=np.float64), np.eye(4))
        return self._align(self.downsample(source, voxel_m), vmap, guess, threshold_m)

    def _align(
        self, source: FloatArray, voxel_map: object, guess: FloatArray, threshold_m: float
    ) -> FloatArray:
        m = self._icp.align_points_to_map(
            points=source,
            voxel_map=voxel_map,
            initial_guess=_to_matrix(guess),
            max_correspondance_distance=3.0 * threshold_m,
            kernel=self.config.kernel_factor * threshold_m,
        )
        return _to_se2(np.asarray(m))

    def process(
        self, scan_points_xy: ArrayLike, odom_pose: ArrayLike, stamp_s: float
    ) -> MapperResult:
        """Register one scan and add it to the local map.

        Args:
            scan_points_xy: ``(N, 2)`` returns in the sensor frame, metres (no-return beams
                left out); points outside [min_range_m, max_range_m) are dropped here.
            odom_pose: the wheel odometry pose (x_m, y_m, yaw_rad) at the scan's time.
            stamp_s: the scan's stamp, seconds (passed through to the result).

        Raises:
            MapperError: wrong shapes or non-finite values.
        """
        cfg = self.config
        pts = np.asarray(scan_points_xy, dtype=np.float64)
        odom = np.asarray(odom_pose, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2:
            raise MapperError(f"scan points must be (N, 2), got {pts.shape}")
        if odom.shape != (3,) or not np.all(np.isfinite(odom)):
            raise MapperError(f"odometry pose must be 3 finite numbers, got {odom!r}")
        r = np.hypot(pts[:, 0], pts[:, 1])
        keep = np.isfinite(r) & (r >= cfg.min_range_m) & (r < cfg.max_range_m)
        pts3 = np.zeros((int(keep.sum()), 3))
        pts3[:, :2] = pts[keep]
        fine_frame = self._downsample(pts3, 0.5 * cfg.voxel_size_m) if len(pts3) else pts3
        source = (
            self._downsample(fine_frame, cfg.source_voxel_factor * cfg.voxel_size_m)
            if len(pts3)
            else pts3
        )

        if self._last_pose is None or self._last_odom is None:
            guess = odom.copy() if self._start_pose is None else self._start_pose.copy()
        else:
            guess = se2_compose(self._last_pose, se2_between(self._last_odom, odom))
        adaptive_m = float(self._threshold.get_threshold())
        threshold_m = cfg.fixed_threshold_m or adaptive_m
        registered = False
        pose = guess
        has_map = self._last_pose is not None or self._start_pose is not None
        if has_map and len(source) >= cfg.min_points:
            if self._coarse_map is not None and cfg.coarse_voxel_size_m is not None:
                coarse_source = self._downsample(fine_frame, cfg.coarse_voxel_size_m)
                coarse_m = max(cfg.coarse_voxel_size_m, adaptive_m)
                pose = self._align(coarse_source, self._coarse_map, pose, coarse_m)
            pose = self._align(source, self._fine_map, pose, threshold_m)
            registered = True
            deviation = se2_between(guess, pose)
            self._threshold.update_model_deviation(_to_matrix(deviation))
        pose_m = _to_matrix(pose)
        if len(fine_frame) and not self.frozen:
            self._fine_map.update(fine_frame, pose_m)
            if self._coarse_map is not None and cfg.coarse_voxel_size_m is not None:
                coarse_frame = self._downsample(fine_frame, 0.5 * cfg.coarse_voxel_size_m)
                self._coarse_map.update(coarse_frame, pose_m)
        self._last_pose = pose
        self._last_odom = odom
        self.scans_processed += 1
        correction = se2_compose(pose, se2_inverse(odom))
        return MapperResult(
            stamp_s=float(stamp_s),
            pose_xyyaw=(float(pose[0]), float(pose[1]), float(wrap_angle_rad(pose[2]))),
            map_to_odom_xyyaw=(
                float(correction[0]),
                float(correction[1]),
                float(wrap_angle_rad(correction[2])),
            ),
            registered=registered,
            points_used=len(source),
            threshold_m=threshold_m,
            correction_m=float(np.hypot(*(pose[:2] - guess[:2]))),
        )
