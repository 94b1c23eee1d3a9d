"""Where the robot is in a kept map: registration of one scan against the whole map.

:class:`MapMatcher` holds a kept map's points (map frame) as kiss-icp voxel maps (coarse and
fine, the front end's voxel sizes) and a k-d tree. :meth:`MapMatcher.refine` registers a
scan from a guess and scores it: the *score* is the fraction of the scan's points that land
within ``inlier_m`` of a map point. :meth:`MapMatcher.relocalise` is the global search used
when the start is unknown: every keyframe pose of the map (thinned to one per
``candidate_spacing_m``) under ``headings`` evenly spaced headings is a hypothesis; each is
registered coarse, the best ``refine_best`` distinct results of that (farther apart than
``distinct_m`` or ``distinct_rad``) fine, and the best-scoring pose is accepted when

- its score is at least ``min_score``, and
- no hypothesis that ended elsewhere (farther than ``distinct_m`` or ``distinct_rad``)
  scores within ``ambiguity_margin`` of it (a symmetric room would otherwise be guessed).

Otherwise the attempt fails with the reason; nothing is guessed. Pure: no threads, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from offboard.mapper import MapperConfig, MapperError, _to_matrix, _to_se2
from offboard.metrics import wrap_angle_rad

__all__ = ["Localisation", "MapMatcher", "RelocaliseConfig"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class RelocaliseConfig:
    """Acceptance rules of :meth:`MapMatcher.refine` and :meth:`MapMatcher.relocalise`."""

    inlier_m: float = 0.1
    """A scan point within this of a map point is an inlier."""
    min_score: float = 0.6
    """The least inlier fraction of an accepted pose."""
    headings: int = 8
    """Headings tried at each candidate position (global search)."""
    candidate_spacing_m: float = 0.5
    """Keyframe positions closer than this to an earlier candidate are skipped."""
    refine_best: int = 12
    """Hypotheses registered fine after the coarse pass."""
    distinct_m: float = 0.5
    distinct_rad: float = 0.5
    ambiguity_margin: float = 0.1
    """A distinct hypothesis scoring within this of the best makes the search ambiguous."""


@dataclass(frozen=True, slots=True)
class Localisation:
    """The outcome of a registration in the kept map.

    Attributes:
        ok: the pose is accepted.
        pose_xyyaw: the registered pose (map frame); the best one found when not ok.
        score: its inlier fraction.
        runner_up: the best score of a distinct hypothesis (global search; 0 otherwise).
        hypotheses: how many were tried.
        reason: why it was not accepted ('' when ok).
    """

    ok: bool
    pose_xyyaw: tuple[float, float, float]
    score: float
    runner_up: float = 0.0
    hypotheses: int = 1
    reason: str = ""


class MapMatcher:
    """A kept map's points, ready for scan registration (see the module docstring)."""

    def __init__(self, map_points_xy: ArrayLike, keyframe_poses: ArrayLike,
                 config: MapperConfig | None = None,
                 relocalise: RelocaliseConfig | None = None) -> None:
        try:
            from kiss_icp.mapping import VoxelHashMap
            from kiss_icp.registration import Registration
            from kiss_icp.voxelization import voxel_down_sample
        except ImportError as exc:
            raise MapperError(
                "localisation needs kiss-icp: pip install 'convoy-runtime[offboard]'"
            ) from exc
        pts = np.asarray(map_points_xy, dtype=np.float64).reshape(-1, 2)
        if len(pts) < 10:
            raise MapperError(f"a kept map needs points to localise in, it has {len(pts)}")
        self._thin = voxel_down_sample
        self.config = config or MapperConfig()
        self.rules = relocalise or RelocaliseConfig()
        self.keyframe_poses = np.asarray(keyframe_poses, dtype=np.float64).reshape(-1, 3)
        cfg = self.config
        p3 = np.zeros((len(pts), 3))
        p3[:, :2] = pts
        self._maps: list[tuple[object, float, float]] = []
        steps = ([(cfg.coarse_voxel_size_m, 2.0 * cfg.coarse_voxel_size_m)]
                 if cfg.coarse_voxel_size_m is not None else [])
        steps.append((cfg.voxel_size_m, 3.0 * cfg.voxel_size_m))
        for voxel_m, threshold_m in steps:
            vmap = VoxelHashMap(voxel_m, 1e9, cfg.max_points_per_voxel)
            vmap.update(p3, np.eye(4))
            self._maps.append((vmap, voxel_m, threshold_m))
        self._icp = Registration(cfg.max_iterations, cfg.convergence, cfg.max_threads)
        self._tree = cKDTree(pts)

    def _scan3(self, scan_points_xy: ArrayLike) -> FloatArray:
        pts = np.asarray(scan_points_xy, dtype=np.float64).reshape(-1, 2)
        r = np.hypot(pts[:, 0], pts[:, 1])
        keep = np.isfinite(r) & (r >= self.config.min_range_m) & (r < self.config.max_range_m)
        p3 = np.zeros((int(keep.sum()), 3))
        p3[:, :2] = pts[keep]
        if not len(p3):
            return p3
        return np.asarray(self._thin(p3, 0.5 * self.config.voxel_size_m))

    def _align(self, p3: FloatArray, guess: FloatArray, steps: slice) -> FloatArray:
        pose = guess
        for vmap, voxel_m, threshold_m in self._maps[steps]:
            src = np.asarray(self._thin(p3, voxel_m))
            m = self._icp.align_points_to_map(
                points=src, voxel_map=vmap,
                initial_guess=_to_matrix(pose),
                max_correspondance_distance=3.0 * threshold_m,
                kernel=self.config.kernel_factor * threshold_m)
            pose = _to_se2(np.asarray(m))
        return pose

    def score(self, scan_points_xy: ArrayLike, pose_xyyaw: ArrayLike) -> float:
        """The inlier fraction of the scan placed at ``pose_xyyaw``."""
        return self._score(self._scan3(scan_points_xy), np.asarray(pose_xyyaw, np.float64))

    def _score(self, p3: FloatArray, pose: FloatArray) -> float:
        if not len(p3):
            return 0.0
        c, s = math.cos(pose[2]), math.sin(pose[2])
        moved = np.column_stack([pose[0] + c * p3[:, 0] - s * p3[:, 1],
                                 pose[1] + s * p3[:, 0] + c * p3[:, 1]])
        dist, _ = self._tree.query(moved, distance_upper_bound=self.rules.inlier_m)
        return float(np.mean(np.isfinite(dist)))

    def _distinct(self, a: FloatArray, b: FloatArray) -> bool:
        return bool(math.hypot(a[0] - b[0], a[1] - b[1]) > self.rules.distinct_m
                    or abs(float(wrap_angle_rad(a[2] - b[2]))) > self.rules.distinct_rad)

    def _too_few(self, p3: FloatArray) -> bool:
        return len(p3) < self.config.min_points

    def refine(self, scan_points_xy: ArrayLike, guess_xyyaw: ArrayLike) -> Localisation:
        """Register the scan (axle frame, metres) from ``guess_xyyaw`` and score the result."""
        p3 = self._scan3(scan_points_xy)
        guess = np.asarray(guess_xyyaw, dtype=np.float64)
        if self._too_few(p3):
            return Localisation(False, _t(guess), 0.0,
                                reason=f"the scan has {len(p3)} usable points")
        pose = self._align(p3, guess, slice(None))
        score = self._score(p3, pose)
        ok = score >= self.rules.min_score
        return Localisation(ok, _t(pose), score, reason="" if ok else (
            f"the scan matches the map at {100 * score:.0f} % of its points from the start "
            f"pose, below {100 * self.rules.min_score:.0f} %"))

    def candidates(self) -> FloatArray:
        """The global search's hypotheses ``(H, 3)``: thinned keyframe positions × headings."""
        rules = self.rules
        kept: list[FloatArray] = []
        for pose in self.keyframe_poses:
            if all(math.hypot(*(pose[:2] - k[:2])) >= rules.candidate_spacing_m for k in kept):
                kept.append(pose)
        out = [np.array([k[0], k[1], float(wrap_angle_rad(k[2] + 2 * math.pi * h
                                                          / rules.headings))])
               for k in kept for h in range(rules.headings)]
        return np.asarray(out).reshape(-1, 3)

    def relocalise(self, scan_points_xy: ArrayLike) -> Localisation:
        """The global search (module docstring): the pose of the scan in the map, or why not."""
        rules = self.rules
        p3 = self._scan3(scan_points_xy)
        hyps = self.candidates()
        if self._too_few(p3) or not len(hyps):
            return Localisation(False, (0.0, 0.0, 0.0), 0.0, hypotheses=len(hyps),
                                reason=f"the scan has {len(p3)} usable points")
        coarse = slice(0, len(self._maps) - 1) if len(self._maps) > 1 else slice(None)
        first = [self._align(p3, h, coarse) for h in hyps]
        first_scores = np.array([self._score(p3, p) for p in first])
        # The best distinct coarse results go on to the fine pass: many hypotheses converge
        # to the same pose, and the runner-up that makes a search ambiguous (the other end
        # of a symmetric hall) must be among those compared.
        order: list[int] = []
        for i in np.argsort(-first_scores):
            if all(self._distinct(first[i], first[j]) for j in order):
                order.append(int(i))
            if len(order) == rules.refine_best:
                break
        fine = [self._align(p3, first[i], slice(len(self._maps) - 1, None)) for i in order]
        scores = np.array([self._score(p3, p) for p in fine])
        best = int(np.argmax(scores))
        pose, score = fine[best], float(scores[best])
        runner_up = 0.0
        for p, sc in zip(fine, scores, strict=True):
            if self._distinct(p, pose):
                runner_up = max(runner_up, float(sc))
        if score < rules.min_score:
            return Localisation(False, _t(pose), score, runner_up, len(hyps), (
                f"no pose found: the best of {len(hyps)} hypotheses matches "
                f"{100 * score:.0f} % of the scan, below {100 * rules.min_score:.0f} %"))
        if runner_up > score - rules.ambiguity_margin:
            return Localisation(False, _t(pose), score, runner_up, len(hyps), (
                f"ambiguous: two distinct poses match {100 * score:.0f} % and "
                f"{100 * runner_up:.0f} % of the scan"))
        return Localisation(True, _t(pose), score, runner_up, len(hyps))


def _t(p: FloatArray) -> tuple[float, float, float]:
    return (float(p[0]), float(p[1]), float(wrap_angle_rad(p[2])))
