"""Loop-closing SLAM back end: a pose graph over keyframes of the kiss-icp front end.

:class:`PoseGraphMapper` feeds every scan to :class:`offboard.mapper.Mapper` (scan-to-map
registration seeded with wheel odometry, unchanged) and keeps a graph of keyframes, one
every ``keyframe_distance_m`` of travel or ``keyframe_angle_rad`` of turn:

- **Odometry edges.** Between consecutive keyframes two Pose2 factors on the same relative
  motion: the front end's registration (fixed sigmas, a Huber kernel so a registration that
  slipped cannot drag the graph), and the wheel odometry, its sigmas grown with the distance
  and the turn travelled (``odom_*``). The optimum weighs them, so locally the graph is never
  worse than the better of the two.
- **Loop edges.** Place recognition is geometric: every ``loop_check_distance_m`` the newest
  keyframe looks for older ones (at least ``loop_min_travel_m`` of travel back) whose
  optimised position is within ``loop_search_radius_m`` (grown by ``loop_radius_per_m`` per
  metre travelled since the last accepted closure, as the drift grows). The nearest is
  verified by registration: a submap of the newest keyframes (``loop_submap_m`` of travel) is
  aligned with kiss-icp's ICP (coarse, then fine) to a submap around the candidate, starting
  from the graph's current relative pose; it is accepted when at least
  ``loop_min_inlier_fraction`` of its points land within ``loop_inlier_m`` of the candidate's
  points. An accepted closure is a Pose2 factor under a Cauchy kernel, so one that slips past
  the check is down-weighted by the optimiser instead of bending the map.
- **Optimisation.** gtsam's iSAM2, incrementally: every ``isam_batch`` keyframes are one
  update (a closure is added at once); a closure adds ``loop_extra_iterations`` more, then
  every keyframe pose is read back.

Poses of scans between keyframes follow their keyframe: optimised keyframe pose composed
with the front end's motion since it. :meth:`PoseGraphMapper.process` returns, per scan, the
same :class:`MapperResult` as the front end, the pose and the ``map_to_odom`` correction
taken from the graph; :meth:`PoseGraphMapper.closures` counts the loops found, accepted and
rejected; :meth:`PoseGraphMapper.keyframe_poses` are what a grid is rebuilt from.

The core is pure (no threads, no I/O), like the front end.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import IntEnum
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree

from offboard.mapper import Mapper, MapperConfig, MapperError, MapperResult
from offboard.metrics import se2_between, se2_compose, se2_inverse, wrap_angle_rad

__all__ = [
    "CorrectionLimiter",
    "Edge",
    "EdgeKind",
    "Keyframe",
    "LoopClosureStats",
    "PoseGraphConfig",
    "PoseGraphMapper",
]

FloatArray = NDArray[np.float64]


class PoseGraphConfig(BaseModel):
    """Pose graph parameters (metres, radians)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    keyframe_distance_m: float = Field(default=0.3, ge=0.0, description="travel between keyframes")
    keyframe_angle_rad: float = Field(default=0.3, gt=0.0, description="turn between keyframes")
    registration_sigma_xy_m: float = Field(
        default=0.02, gt=0.0, description="front end's relative motion between keyframes: x, y"
    )
    registration_sigma_yaw_rad: float = Field(default=0.003, gt=0.0)
    registration_huber: float = Field(
        default=1.345, gt=0.0, description="Huber kernel width on registration edges (sigmas)"
    )
    odom_forward_frac: float = Field(default=0.05, ge=0.0, description="forward σ per metre")
    odom_lateral_frac: float = Field(default=0.02, ge=0.0, description="lateral σ per metre")
    odom_floor_m: float = Field(default=0.005, gt=0.0, description="σ floor per scan step")
    odom_turn_frac: float = Field(default=0.05, ge=0.0, description="heading σ per radian turned")
    odom_heading_floor_rad: float = Field(default=0.01, gt=0.0, description="σ floor per step")
    loop_closure: bool = Field(default=True, description="False: odometry edges only")
    loop_check_distance_m: float = Field(
        default=1.0, gt=0.0, description="travel between two searches for a loop"
    )
    loop_check_after_closure_m: float = Field(
        default=1.0, ge=0.0, description="after an accepted closure, the next search waits "
        "this much travel (consecutive closures along a revisit add little)",
    )
    loop_min_travel_m: float = Field(
        default=8.0, gt=0.0, description="a candidate is at least this much travel back"
    )
    loop_search_radius_m: float = Field(
        default=3.0, gt=0.0, description="candidates within this of the newest keyframe"
    )
    loop_radius_per_m: float = Field(
        default=0.02, ge=0.0, description="search radius growth per metre since the last loop"
    )
    loop_max_radius_m: float = Field(default=6.0, gt=0.0)
    loop_submap_m: float = Field(
        default=4.0, gt=0.0, description="travel of keyframes in each submap registered"
    )
    loop_inlier_m: float = Field(default=0.15, gt=0.0, description="inlier distance, verification")
    loop_min_inlier_fraction: float = Field(default=0.45, gt=0.0, le=1.0)
    loop_min_points: int = Field(default=100, ge=10)
    loop_max_correction_m: float = Field(
        default=3.0, gt=0.0, description="registration moving the guess farther: rejected"
    )
    loop_sigma_xy_m: float = Field(default=0.05, gt=0.0)
    loop_sigma_yaw_rad: float = Field(default=0.01, gt=0.0)
    loop_cauchy: float = Field(default=1.0, gt=0.0, description="Cauchy kernel width (sigmas)")
    loop_extra_iterations: int = Field(default=1, ge=0)
    isam_batch: int = Field(
        default=1, ge=1, description="keyframes added to iSAM2 per update (a closure: at once); "
        "the waiting ones follow the front end from the last optimised keyframe",
    )
    relinearize_threshold: float = Field(
        default=0.01, gt=0.0, description="iSAM2: variables whose update exceeds this relinearize"
    )


@dataclass(frozen=True, slots=True)
class LoopClosureStats:
    """Loop closures so far: candidates ``found`` by the search, ``accepted`` by the
    registration check (and added to the graph), ``rejected`` by it."""

    found: int = 0
    accepted: int = 0
    rejected: int = 0


class EdgeKind(IntEnum):
    """What a pose graph edge was made from (its noise model follows from it)."""

    REGISTRATION = 0
    """The front end's relative motion between consecutive keyframes (Huber kernel)."""
    ODOMETRY = 1
    """The wheel odometry's relative motion between consecutive keyframes (Gaussian)."""
    LOOP = 2
    """A verified loop closure, or the link of a loaded map's first new keyframe (Cauchy)."""


@dataclass(frozen=True, slots=True)
class Edge:
    """One Pose2 factor of the graph: ``rel`` is keyframe ``j`` seen from keyframe ``i``."""

    i: int
    j: int
    rel: FloatArray
    sigmas: FloatArray
    kind: EdgeKind


@dataclass
class Keyframe:
    """One graph node: the scan's points (robot frame) and the poses it was made with."""

    index: int
    scan_index: int
    points_xy: NDArray[np.float32]
    front_pose: FloatArray
    odom_pose: FloatArray
    travel_m: float
    edges_to: list[int] = field(default_factory=list)


def _import_gtsam() -> Any:
    try:
        import gtsam
    except ImportError as exc:
        raise MapperError(
            "loop closure needs gtsam: pip install 'convoy-runtime[offboard]'"
        ) from exc
    return gtsam


class PoseGraphMapper:
    """The front end (:class:`Mapper`) plus a keyframe pose graph with loop closures.

    The map frame coincides with the odometry frame at the first scan. Not thread-safe.
    """

    def __init__(
        self, config: MapperConfig | None = None, graph: PoseGraphConfig | None = None
    ) -> None:
        self.front = Mapper(config)
        self.config = self.front.config
        self.graph_config = graph or PoseGraphConfig()
        gt = _import_gtsam()
        self._gt = gt
        params = gt.ISAM2Params()
        params.setRelinearizeThreshold(self.graph_config.relinearize_threshold)
        params.relinearizeSkip = 1
        self._isam = gt.ISAM2(params)
        self._pending_graph = gt.NonlinearFactorGraph()
        self._pending_values = gt.Values()
        self._pending_keys: list[int] = []
        self.keyframes: list[Keyframe] = []
        self.loops: list[tuple[int, int, FloatArray]] = []
        """Accepted loop edges: (older keyframe, newer keyframe, relative pose older → newer)."""
        self.edges: list[Edge] = []
        """Every factor between keyframes, in the order added (what a saved map keeps)."""
        self._poses: FloatArray = np.zeros((0, 3))
        self._travel: FloatArray = np.zeros(0)
        self._stats = LoopClosureStats()
        self._travel_m = 0.0
        self._odom_var = np.zeros(3)
        self._last_odom: FloatArray | None = None
        self._last_check_travel_m = -math.inf
        self._last_loop_travel_m = 0.0
        self.scans_processed = 0
        self.optimisations = 0
        self.loaded_keyframes = 0
        """Keyframes that came from a kept map (:meth:`load`); the new ones follow them."""
        self._anchor_pending = False

    def load(self, poses: ArrayLike, travel_m: ArrayLike,
             points_xy: list[NDArray[np.float32]], edges: list[Edge],
             start_pose_xyyaw: ArrayLike) -> None:
        """Start from a kept map's graph (call before the first scan).

        The saved keyframes (optimised ``poses``, map frame; ``points_xy`` in each keyframe's
        frame) and ``edges`` become the graph, keyframe 0 held by a prior as when it was
        built; the front end is seeded with the map's points around ``start_pose_xyyaw`` (the
        robot's map pose at the first scan). The first new keyframe is tied to the nearest
        loaded one by a loop-kind edge from its registered pose, and the travel counter
        continues past ``loop_min_travel_m`` so that every loaded keyframe is a loop
        candidate at once.

        Raises:
            MapperError: after the first scan, or inconsistent arrays.
        """
        if self.keyframes or self.scans_processed:
            raise MapperError("load a kept map before the first scan")
        p = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
        travel = np.asarray(travel_m, dtype=np.float64).reshape(-1)
        if len(p) == 0 or len(travel) != len(p) or len(points_xy) != len(p):
            raise MapperError(f"a kept map needs as many poses ({len(p)}), travels "
                              f"({len(travel)}) and point sets ({len(points_xy)}), at least one")
        gt = self._gt
        for k, (pose, pts) in enumerate(zip(p, points_xy, strict=True)):
            self.keyframes.append(Keyframe(index=k, scan_index=-1, points_xy=pts,
                                           front_pose=pose.copy(), odom_pose=pose.copy(),
                                           travel_m=float(travel[k])))
            self._pending_values.insert(k, gt.Pose2(*pose))
        self._pending_graph.add(gt.PriorFactorPose2(0, gt.Pose2(*p[0]),
                                                    gt.noiseModel.Isotropic.Sigma(3, 1e-6)))
        for edge in edges:
            if not (0 <= edge.i < len(p) and 0 <= edge.j < len(p)):
                raise MapperError(f"edge {edge.i} -> {edge.j} names a keyframe outside "
                                  f"0..{len(p) - 1}")
            self._add_edge(edge)
        self._poses = p.copy()
        self._travel = travel.copy()
        self._pending_keys = list(range(len(p)))
        self._flush(read_all=True)
        self._travel_m = float(travel.max()) + self.graph_config.loop_min_travel_m
        self._last_loop_travel_m = self._travel_m
        self.loaded_keyframes = len(p)
        self._anchor_pending = True
        world = self.map_points_xy()
        self.front.seed(world, start_pose_xyyaw)

    def map_points_xy(self) -> FloatArray:
        """Every keyframe's points on its optimised pose, ``(N, 2)`` map frame (metres)."""
        chunks = []
        for pose, kf in zip(self._poses, self.keyframes, strict=True):
            if not len(kf.points_xy):
                continue
            pts = kf.points_xy.astype(np.float64)
            c, s = math.cos(pose[2]), math.sin(pose[2])
            chunks.append(np.column_stack([pose[0] + c * pts[:, 0] - s * pts[:, 1],
                                           pose[1] + s * pts[:, 0] + c * pts[:, 1]]))
        return np.vstack(chunks) if chunks else np.zeros((0, 2))

    # -- accessors --------------------------------------------------------------------------

    def closures(self) -> LoopClosureStats:
        """Loop closures found / accepted / rejected so far."""
        return self._stats

    def keyframe_poses(self) -> FloatArray:
        """``(K, 3)`` optimised keyframe poses, map frame (waiting keyframes optimised first)."""
        self.flush()
        return self._poses.copy()

    def scan_pose(self, keyframe: int, front_pose: ArrayLike) -> FloatArray:
        """The map pose of a scan registered at ``front_pose`` after keyframe ``keyframe``."""
        kf = self.keyframes[keyframe]
        return se2_compose(self._poses[keyframe], se2_between(kf.front_pose, front_pose))

    def bridged_scan_poses(self, keyframe_of: ArrayLike, odom_poses: ArrayLike) -> FloatArray:
        """Final map poses of every scan processed, bridged between optimised keyframes by the
        wheel odometry.

        Scan ``s`` (``keyframe_of[s]``: the newest keyframe when it was processed, its
        ``odom_poses[s]``) is placed on that keyframe's optimised pose by the odometry since
        it; what the odometry then misses of the next optimised keyframe is spread along the
        way by distance travelled, so the scan just before the next keyframe meets it. Over
        the few decimetres between keyframes the wheel odometry is locally the better of the
        two inputs (on freiburg-079, 9 cm between scans, keyframes 0.3 m apart: RPE@1 m 3.77
        cm bridged by the front end, 2.32 cm so), and the keyframes carry both. Scans after
        the last keyframe follow the odometry from it. A keyframe's own scan is its pose.

        Returns ``(N, 3)`` poses, map frame. Raises MapperError: arrays that do not match.
        """
        self.flush()
        kof = np.asarray(keyframe_of, dtype=np.int64).reshape(-1)
        odom = np.asarray(odom_poses, dtype=np.float64).reshape(-1, 3)
        if len(kof) != len(odom) or (len(kof) and not (
                kof.min() >= 0 and kof.max() < len(self.keyframes))):
            raise MapperError(f"need one keyframe index (0..{len(self.keyframes) - 1}) per "
                              f"odometry pose, got {len(kof)} for {len(odom)}")
        k_odom = np.array([k.odom_pose for k in self.keyframes]).reshape(-1, 3)
        k_scan = np.array([k.scan_index for k in self.keyframes], dtype=np.int64)
        travel = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(odom[:, :2], axis=0).T))])
        base = self._poses[kof]
        poses = se2_compose(base, se2_between(k_odom[kof], odom))
        nxt = np.minimum(kof + 1, len(self.keyframes) - 1)
        bridge = (nxt > kof) & (k_scan[kof] >= 0) & (k_scan[nxt] < len(odom))
        if bridge.any():
            i, n = kof[bridge], nxt[bridge]
            predicted = se2_compose(base[bridge], se2_between(k_odom[i], k_odom[n]))
            missed = se2_between(predicted, self._poses[n])
            start, end = travel[k_scan[i]], travel[k_scan[n]]
            span = end - start
            t = np.where(span > 1e-9, (travel[bridge] - start) / np.maximum(span, 1e-9), 1.0)
            # The share t of the miss, applied where the prediction is, moves the scan.
            shift = se2_compose(se2_compose(predicted, t[:, None] * missed),
                                se2_inverse(predicted))
            poses[bridge] = se2_compose(shift, poses[bridge])
        return poses

    # -- processing -------------------------------------------------------------------------

    def process(
        self, scan_points_xy: ArrayLike, odom_pose: ArrayLike, stamp_s: float
    ) -> MapperResult:
        """Register one scan (see :meth:`Mapper.process`) and update the graph.

        Raises:
            MapperError: wrong shapes or non-finite values.
        """
        result = self.front.process(scan_points_xy, odom_pose, stamp_s)
        odom = np.asarray(odom_pose, dtype=np.float64)
        front = np.asarray(result.pose_xyyaw)
        cfg = self.graph_config
        if self._last_odom is not None:
            step = se2_between(self._last_odom, odom)
            length = float(np.hypot(step[0], step[1]))
            self._travel_m += length
            self._odom_var += np.array([
                (cfg.odom_forward_frac * abs(step[0])) ** 2 + cfg.odom_floor_m**2,
                (cfg.odom_lateral_frac * length + cfg.odom_floor_m) ** 2,
                (cfg.odom_turn_frac * abs(float(step[2]))) ** 2 + cfg.odom_heading_floor_rad**2,
            ])
        self._last_odom = odom
        self.scans_processed += 1
        if self._is_keyframe(front):
            self._add_keyframe(np.asarray(scan_points_xy, dtype=np.float64), front, odom)
        pose = self.scan_pose(len(self.keyframes) - 1, front)
        correction = se2_compose(pose, se2_inverse(odom))
        return replace(
            result,
            pose_xyyaw=(float(pose[0]), float(pose[1]), float(wrap_angle_rad(pose[2]))),
            map_to_odom_xyyaw=(float(correction[0]), float(correction[1]),
                               float(wrap_angle_rad(correction[2]))),
        )

    def _is_keyframe(self, front: FloatArray) -> bool:
        if not self.keyframes:
            return True
        last = self.keyframes[-1]
        rel = se2_between(last.front_pose, front)
        cfg = self.graph_config
        return bool(
            np.hypot(rel[0], rel[1]) >= cfg.keyframe_distance_m
            or abs(float(rel[2])) >= cfg.keyframe_angle_rad
        )

    def _add_keyframe(self, pts: FloatArray, front: FloatArray, odom: FloatArray) -> None:
        gt, cfg = self._gt, self.graph_config
        r = np.hypot(pts[:, 0], pts[:, 1]) if len(pts) else np.zeros(0)
        keep = (r >= self.config.min_range_m) & (r < self.config.max_range_m)
        kf = Keyframe(
            index=len(self.keyframes), scan_index=self.scans_processed - 1,
            points_xy=pts[keep].astype(np.float32), front_pose=front.copy(),
            odom_pose=odom.copy(), travel_m=self._travel_m,
        )
        graph, values = self._pending_graph, self._pending_values
        if not self.keyframes:
            guess = front.copy()
            graph.add(gt.PriorFactorPose2(0, gt.Pose2(*guess),
                                          gt.noiseModel.Isotropic.Sigma(3, 1e-6)))
        elif self._anchor_pending:
            # The first keyframe in a kept map: tied to the nearest loaded keyframe by its
            # registration in that map (the wheel odometry knows nothing of the old frame).
            self._anchor_pending = False
            d = np.hypot(*(self._poses[:, :2] - front[:2]).T)
            near = int(np.argmin(d))
            self._add_edge(Edge(near, kf.index, se2_between(self._poses[near], front),
                                np.array([cfg.loop_sigma_xy_m, cfg.loop_sigma_xy_m,
                                          cfg.loop_sigma_yaw_rad]), EdgeKind.LOOP))
            guess = front.copy()
        else:
            prev = self.keyframes[-1]
            reg = se2_between(prev.front_pose, front)
            self._add_edge(Edge(prev.index, kf.index, reg, np.array([
                cfg.registration_sigma_xy_m, cfg.registration_sigma_xy_m,
                cfg.registration_sigma_yaw_rad]), EdgeKind.REGISTRATION))
            wheel = se2_between(prev.odom_pose, odom)
            self._add_edge(Edge(prev.index, kf.index, wheel, np.sqrt(self._odom_var),
                                EdgeKind.ODOMETRY))
            guess = se2_compose(self._poses[prev.index], reg)
        values.insert(kf.index, gt.Pose2(*guess))
        self._odom_var = np.zeros(3)
        self.keyframes.append(kf)
        self._poses = np.vstack([self._poses, guess[None, :]])
        self._travel = np.append(self._travel, kf.travel_m)
        loop = self._find_loop(kf) if cfg.loop_closure else None
        if loop is not None:
            j, rel = loop
            self._add_edge(Edge(j, kf.index, rel, np.array([
                cfg.loop_sigma_xy_m, cfg.loop_sigma_xy_m, cfg.loop_sigma_yaw_rad]),
                EdgeKind.LOOP))
            kf.edges_to.append(j)
            self.loops.append((j, kf.index, rel))
        self._pending_keys.append(kf.index)
        if loop is not None:
            self._last_loop_travel_m = kf.travel_m
        if loop is not None or len(self._pending_keys) >= cfg.isam_batch:
            self._flush(read_all=loop is not None)

    def _add_edge(self, edge: Edge) -> None:
        gt, cfg = self._gt, self.graph_config
        gaussian = gt.noiseModel.Diagonal.Sigmas(np.asarray(edge.sigmas, dtype=np.float64))
        if edge.kind is EdgeKind.REGISTRATION:
            noise = gt.noiseModel.Robust.Create(
                gt.noiseModel.mEstimator.Huber.Create(cfg.registration_huber), gaussian)
        elif edge.kind is EdgeKind.LOOP:
            noise = gt.noiseModel.Robust.Create(
                gt.noiseModel.mEstimator.Cauchy.Create(cfg.loop_cauchy), gaussian)
        else:
            noise = gaussian
        self._pending_graph.add(gt.BetweenFactorPose2(edge.i, edge.j, gt.Pose2(*edge.rel),
                                                      noise))
        self.edges.append(edge)

    def flush(self) -> None:
        """Optimise the keyframes still waiting for their batch (see ``isam_batch``)."""
        if self._pending_keys:
            self._flush(read_all=False)

    def _flush(self, *, read_all: bool) -> None:
        gt = self._gt
        self._isam.update(self._pending_graph, self._pending_values)
        self.optimisations += 1
        if read_all:
            for _ in range(self.graph_config.loop_extra_iterations):
                self._isam.update()
            self._read_all()
        else:
            for key in self._pending_keys:
                p = self._isam.calculateEstimatePose2(key)
                self._poses[key] = (p.x(), p.y(), p.theta())
        self._pending_graph = gt.NonlinearFactorGraph()
        self._pending_values = gt.Values()
        self._pending_keys = []

    def _read_all(self) -> None:
        est = self._isam.calculateEstimate()
        poses = self._gt.utilities.extractPose2(est)
        keys = sorted(int(k) for k in est.keys())  # noqa: SIM118 (a gtsam KeyVector)
        self._poses[np.asarray(keys)] = np.asarray(poses).reshape(-1, 3)

    # -- loops ------------------------------------------------------------------------------

    def _find_loop(self, kf: Keyframe) -> tuple[int, FloatArray] | None:
        cfg = self.graph_config
        if kf.travel_m - self._last_check_travel_m < cfg.loop_check_distance_m:
            return None
        if kf.travel_m - self._last_loop_travel_m < cfg.loop_check_after_closure_m:
            return None
        self._last_check_travel_m = kf.travel_m
        old = np.flatnonzero(self._travel <= kf.travel_m - cfg.loop_min_travel_m)
        if old.size == 0:
            return None
        radius = min(cfg.loop_max_radius_m, cfg.loop_search_radius_m
                     + cfg.loop_radius_per_m * (kf.travel_m - self._last_loop_travel_m))
        d = np.hypot(*(self._poses[old, :2] - self._poses[kf.index, :2]).T)
        near = old[d <= radius]
        if near.size == 0:
            return None
        j = int(near[np.argmin(d[d <= radius])])
        self._stats = replace(self._stats, found=self._stats.found + 1)
        rel = self._verify(j, kf.index)
        if rel is None:
            self._stats = replace(self._stats, rejected=self._stats.rejected + 1)
            return None
        self._stats = replace(self._stats, accepted=self._stats.accepted + 1)
        return j, rel

    def _submap(self, centre: int, travel_lo: float, travel_hi: float) -> FloatArray:
        """Points of the keyframes with travel in [lo, hi], in keyframe ``centre``'s frame."""
        members = np.flatnonzero((self._travel >= travel_lo) & (self._travel <= travel_hi))
        rels = se2_compose(se2_inverse(self._poses[centre]), self._poses[members])
        chunks = []
        for i, rel in zip(members, rels, strict=True):
            k = self.keyframes[int(i)]
            if not len(k.points_xy):
                continue
            c, s = math.cos(rel[2]), math.sin(rel[2])
            pts = k.points_xy.astype(np.float64)
            chunks.append(np.column_stack([rel[0] + c * pts[:, 0] - s * pts[:, 1],
                                           rel[1] + s * pts[:, 0] + c * pts[:, 1]]))
        return np.vstack(chunks) if chunks else np.zeros((0, 2))

    def _verify(self, j: int, k: int) -> FloatArray | None:
        """The relative pose j → k registered from submaps, or None if the check fails."""
        cfg, mcfg = self.graph_config, self.config
        front = self.front
        half = 0.5 * cfg.loop_submap_m
        tj, tk = self.keyframes[j].travel_m, self.keyframes[k].travel_m
        target = self._submap(j, tj - half, tj + half)
        source = self._submap(k, tk - cfg.loop_submap_m, tk)
        if len(target) < cfg.loop_min_points or len(source) < cfg.loop_min_points:
            return None
        guess = se2_between(self._poses[j], self._poses[k])
        t3 = np.zeros((len(target), 3))
        t3[:, :2] = target
        s3 = np.zeros((len(source), 3))
        s3[:, :2] = source
        s3 = front.downsample(s3, 0.5 * mcfg.voxel_size_m)
        pose = guess
        steps: list[tuple[float, float]] = []
        if mcfg.coarse_voxel_size_m is not None:
            steps.append((mcfg.coarse_voxel_size_m, 2.0 * mcfg.coarse_voxel_size_m))
        steps.append((mcfg.voxel_size_m, 3.0 * mcfg.voxel_size_m))
        for voxel_m, threshold_m in steps:
            pose = front.align_to_points(s3, t3, pose, voxel_m=voxel_m, threshold_m=threshold_m)
        if float(np.hypot(*(pose[:2] - guess[:2]))) > cfg.loop_max_correction_m:
            return None
        c, s = math.cos(pose[2]), math.sin(pose[2])
        moved = np.column_stack([pose[0] + c * s3[:, 0] - s * s3[:, 1],
                                 pose[1] + s * s3[:, 0] + c * s3[:, 1]])
        dist, _ = cKDTree(target).query(moved, distance_upper_bound=cfg.loop_inlier_m)
        if float(np.mean(np.isfinite(dist))) < cfg.loop_min_inlier_fraction:
            return None
        return pose


class CorrectionLimiter:
    """The map→odom correction as published: it follows the optimised one at a bounded rate.

    A loop closure moves the optimised map pose, and with it the correction, at once by as
    much as the drift it removed. Published as is, the robot's map pose would jump; through
    this the published correction moves towards the optimised one by at most
    ``max_speed_mps`` (translation) and ``max_yaw_rate_radps`` (heading) per second of scan
    time, so the pose glides onto the corrected map. The first correction passes unchanged.
    """

    def __init__(self, *, max_speed_mps: float = 0.1, max_yaw_rate_radps: float = 0.1) -> None:
        if max_speed_mps <= 0.0 or max_yaw_rate_radps <= 0.0:
            raise MapperError("correction limits must be positive")
        self.max_speed_mps = max_speed_mps
        self.max_yaw_rate_radps = max_yaw_rate_radps
        self._value: FloatArray | None = None
        self._stamp_s = 0.0

    def step(self, target: ArrayLike, stamp_s: float) -> tuple[float, float, float]:
        """Move towards ``target`` (x_m, y_m, yaw_rad) for the time since the last call."""
        goal = np.asarray(target, dtype=np.float64)
        if self._value is None:
            self._value = goal.copy()
            self._stamp_s = stamp_s
            return (float(goal[0]), float(goal[1]), float(goal[2]))
        dt = max(0.0, stamp_s - self._stamp_s)
        self._stamp_s = max(self._stamp_s, stamp_s)
        delta = goal[:2] - self._value[:2]
        dist = float(np.hypot(delta[0], delta[1]))
        reach = self.max_speed_mps * dt
        if dist > reach:
            delta *= reach / dist
        dyaw = float(wrap_angle_rad(goal[2] - self._value[2]))
        turn = self.max_yaw_rate_radps * dt
        dyaw = max(-turn, min(turn, dyaw))
        self._value = np.array([self._value[0] + delta[0], self._value[1] + delta[1],
                                float(wrap_angle_rad(self._value[2] + dyaw))])
        return (float(self._value[0]), float(self._value[1]), float(self._value[2]))
