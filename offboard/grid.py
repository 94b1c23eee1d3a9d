"""Log-odds occupancy grid that grows as the robot explores, updated from registered scans.

Cell ``[row, col]`` covers ``x ∈ [ox + col·res, ox + (col+1)·res)`` and
``y ∈ [oy + row·res, oy + (row+1)·res)`` where ``(ox, oy)`` is :attr:`GridMap.origin_xy_m`.
Rays are traced by sampling every beam at a third of a cell, all beams of a scan at once with
numpy; each cell is updated at most once per scan (numpy's fancy ``+=`` does not accumulate
duplicates, which is exactly the once-per-scan rule an inverse sensor model wants).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from protocols.errors import ConvoyError

__all__ = ["GridError", "GridExport", "GridMap"]

FloatArray = NDArray[np.float64]

#: Value of never-observed cells in the int8 export (as in ROS's nav_msgs OccupancyGrid).
UNKNOWN = -1


class GridError(ConvoyError):
    """A scan or a query cannot be applied to the grid (bad shapes, non-finite values)."""


@dataclass(frozen=True, slots=True)
class GridExport:
    """The grid as int8 occupancy: -1 unknown, 0 free .. 100 occupied.

    Attributes:
        data: ``(rows, cols)`` int8, row 0 at the lowest y.
        origin_xy_m: map-frame position of the corner of cell ``[0, 0]``.
        resolution_m: cell edge, metres.
    """

    data: NDArray[np.int8]
    origin_xy_m: tuple[float, float]
    resolution_m: float

    @property
    def shape(self) -> tuple[int, int]:
        """``(rows, cols)``."""
        return (int(self.data.shape[0]), int(self.data.shape[1]))


class GridMap:
    """A log-odds occupancy grid in the map frame.

    Args:
        resolution_m: cell edge.
        initial_size_m: side of the first allocation, centred on ``center_xy_m``.
        center_xy_m: where the first allocation is centred.
        growth_margin_m: extra room added around a scan that leaves the bounds.
        l_occ: log-odds added to a cell a beam ends in.
        l_free: log-odds added (negative) to cells a beam crosses.
        l_min, l_max: log-odds clamp, so the map can still change its mind.
        max_free_range_m: free-space rays (no-return beams included) are cut at this range.
    """

    def __init__(
        self,
        *,
        resolution_m: float = 0.05,
        initial_size_m: float = 10.0,
        center_xy_m: tuple[float, float] = (0.0, 0.0),
        growth_margin_m: float = 5.0,
        l_occ: float = 0.85,
        l_free: float = -0.4,
        l_min: float = -2.0,
        l_max: float = 3.5,
        max_free_range_m: float = 30.0,
    ) -> None:
        if resolution_m <= 0.0 or initial_size_m <= 0.0 or growth_margin_m < 0.0:
            raise GridError("resolution, size must be positive and margin non-negative")
        if not l_min < 0.0 < l_max or l_occ <= 0.0 or l_free >= 0.0:
            raise GridError("need l_min < 0 < l_max, l_occ > 0 and l_free < 0")
        self.resolution_m = float(resolution_m)
        self.growth_margin_m = float(growth_margin_m)
        self.l_occ, self.l_free = float(l_occ), float(l_free)
        self.l_min, self.l_max = float(l_min), float(l_max)
        self.max_free_range_m = float(max_free_range_m)
        n = max(1, math.ceil(initial_size_m / resolution_m))
        self.origin_xy_m = (
            center_xy_m[0] - n * resolution_m / 2.0,
            center_xy_m[1] - n * resolution_m / 2.0,
        )
        self.log_odds = np.zeros((n, n), dtype=np.float32)
        self.known = np.zeros((n, n), dtype=bool)
        self.scans_integrated = 0
        self.version = 0

    @classmethod
    def from_export(cls, export: GridExport, **kwargs: Any) -> GridMap:
        """A grid holding ``export``'s cells (-1 unknown, 0..100 occupancy) as log-odds,
        clamped to ``[l_min, l_max]`` (a kept map reloads as certain free and occupied
        cells); ``kwargs`` are the constructor's, ``resolution_m`` taken from the export."""
        data = np.asarray(export.data)
        if data.ndim != 2 or data.size == 0:
            raise GridError(f"a grid export must be a non-empty 2-D array, got {data.shape}")
        grid = cls(resolution_m=export.resolution_m, initial_size_m=export.resolution_m,
                   **kwargs)
        known = data >= 0
        p = np.clip(data.astype(np.float64) / 100.0, 1e-6, 1.0 - 1e-6)
        log_odds = np.clip(np.log(p / (1.0 - p)), grid.l_min, grid.l_max)
        grid.log_odds = np.where(known, log_odds, 0.0).astype(np.float32)
        grid.known = known.copy()
        grid.origin_xy_m = (float(export.origin_xy_m[0]), float(export.origin_xy_m[1]))
        return grid

    @property
    def shape(self) -> tuple[int, int]:
        """``(rows, cols)``."""
        return (int(self.log_odds.shape[0]), int(self.log_odds.shape[1]))

    def world_to_cell(self, xy_m: ArrayLike) -> NDArray[np.int64]:
        """Map-frame points ``(..., 2)`` → integer ``(..., 2)`` as ``(row, col)``; no bound check."""
        p = np.asarray(xy_m, dtype=np.float64)
        col = np.floor((p[..., 0] - self.origin_xy_m[0]) / self.resolution_m)
        row = np.floor((p[..., 1] - self.origin_xy_m[1]) / self.resolution_m)
        return np.stack([row, col], axis=-1).astype(np.int64)

    def cell_to_world(self, rc: ArrayLike) -> FloatArray:
        """Cells ``(..., 2)`` as ``(row, col)`` → map-frame cell centres ``(..., 2)`` (x, y)."""
        c = np.asarray(rc, dtype=np.float64)
        x = self.origin_xy_m[0] + (c[..., 1] + 0.5) * self.resolution_m
        y = self.origin_xy_m[1] + (c[..., 0] + 0.5) * self.resolution_m
        return np.stack([x, y], axis=-1)

    def _ensure_contains(self, lo_xy: FloatArray, hi_xy: FloatArray) -> None:
        res = self.resolution_m
        rows, cols = self.shape
        ox, oy = self.origin_xy_m
        max_x, max_y = ox + cols * res, oy + rows * res
        if lo_xy[0] >= ox and lo_xy[1] >= oy and hi_xy[0] < max_x and hi_xy[1] < max_y:
            return
        margin = self.growth_margin_m
        # Grow by whole cells so existing cells keep their exact boundaries.
        add_left = math.ceil(max(0.0, ox - lo_xy[0] + margin) / res) if lo_xy[0] < ox else 0
        add_bottom = math.ceil(max(0.0, oy - lo_xy[1] + margin) / res) if lo_xy[1] < oy else 0
        add_right = math.ceil((hi_xy[0] - max_x + margin) / res) if hi_xy[0] >= max_x else 0
        add_top = math.ceil((hi_xy[1] - max_y + margin) / res) if hi_xy[1] >= max_y else 0
        new_l = np.zeros((rows + add_bottom + add_top, cols + add_left + add_right), np.float32)
        new_k = np.zeros(new_l.shape, dtype=bool)
        new_l[add_bottom : add_bottom + rows, add_left : add_left + cols] = self.log_odds
        new_k[add_bottom : add_bottom + rows, add_left : add_left + cols] = self.known
        self.log_odds, self.known = new_l, new_k
        self.origin_xy_m = (ox - add_left * res, oy - add_bottom * res)

    def integrate_scan(
        self,
        pose_xyyaw: ArrayLike,
        endpoints_xy: ArrayLike,
        hit: ArrayLike | None = None,
    ) -> None:
        """Ray-trace one registered scan into the grid.

        Args:
            pose_xyyaw: the sensor's map-frame pose (x_m, y_m, yaw_rad).
            endpoints_xy: ``(N, 2)`` beam endpoints in the sensor frame, metres. For no-return
                beams pass the point at the sensor's max range and ``hit = False``.
            hit: ``(N,)`` bool, True where the beam ended on an obstacle; default all True.
        """
        pose = np.asarray(pose_xyyaw, dtype=np.float64)
        pts = np.asarray(endpoints_xy, dtype=np.float64)
        if pose.shape != (3,) or not np.all(np.isfinite(pose)):
            raise GridError(f"pose must be 3 finite numbers, got {pose!r}")
        if pts.ndim != 2 or pts.shape[1] != 2:
            raise GridError(f"endpoints must be (N, 2), got {pts.shape}")
        hits = np.ones(len(pts), dtype=bool) if hit is None else np.asarray(hit, dtype=bool)
        if hits.shape != (len(pts),):
            raise GridError(f"hit mask must be ({len(pts)},), got {hits.shape}")
        finite = np.all(np.isfinite(pts), axis=1)
        pts, hits = pts[finite], hits[finite]
        if len(pts) == 0:
            return
        rng = np.hypot(pts[:, 0], pts[:, 1])
        # Free rays stop at max_free_range_m; a hit beyond it is not marked either.
        too_far = rng > self.max_free_range_m
        hits = hits & ~too_far
        free_len = np.minimum(rng, self.max_free_range_m)
        unit = pts / np.maximum(rng, 1e-9)[:, None]
        c, s = math.cos(pose[2]), math.sin(pose[2])
        rot = np.array([[c, -s], [s, c]])
        ends_world = (pts @ rot.T) + pose[:2]
        free_ends_world = (unit * free_len[:, None]) @ rot.T + pose[:2]
        all_pts = np.vstack([free_ends_world, pose[None, :2], ends_world[hits]])
        self._ensure_contains(all_pts.min(axis=0), all_pts.max(axis=0))

        res = self.resolution_m
        step = res / 3.0
        # Stop free samples half a cell short of a hit so the hit cell is not cleared by its
        # own beam.
        stop = np.where(hits, free_len - 0.5 * res, free_len)
        n_samples = np.maximum(np.ceil(np.maximum(stop, 0.0) / step).astype(np.int64), 0)
        total = int(n_samples.sum())
        rows, cols = self.shape
        flat_l = self.log_odds.reshape(-1)
        flat_k = self.known.reshape(-1)
        if total:
            first = np.cumsum(n_samples) - n_samples
            k = np.arange(total) - np.repeat(first, n_samples)
            dist = np.minimum(k * step, np.repeat(stop, n_samples))
            dirs_world = unit @ rot.T
            # The cells of world_to_cell, without its intermediate arrays: row and column
            # are whole numbers, so the flat index is exact in float64.
            ox, oy = self.origin_xy_m
            col = np.floor((pose[0] + np.repeat(dirs_world[:, 0], n_samples) * dist - ox) / res)
            row = np.floor((pose[1] + np.repeat(dirs_world[:, 1], n_samples) * dist - oy) / res)
            idx = (row * cols + col).astype(np.int64)
            # A cell crossed by several samples or beams is updated once, as fancy indexing
            # assigns duplicates once.
            flat_l[idx] = np.maximum(flat_l[idx] + self.l_free, self.l_min)
            flat_k[idx] = True
        if hits.any():
            rc = self.world_to_cell(ends_world[hits])
            ok = (rc[:, 0] >= 0) & (rc[:, 0] < rows) & (rc[:, 1] >= 0) & (rc[:, 1] < cols)
            idx = rc[ok, 0] * cols + rc[ok, 1]
            flat_l[idx] += self.l_occ
            flat_k[idx] = True
            flat_l[idx] = np.minimum(flat_l[idx], self.l_max)
        self.scans_integrated += 1
        self.version += 1

    def integrate_ranges(
        self,
        pose_xyyaw: ArrayLike,
        ranges_m: ArrayLike,
        angles_rad: ArrayLike,
        *,
        max_range_m: float,
        min_range_m: float = 0.0,
        no_return: ArrayLike | None = None,
    ) -> None:
        """Ray-trace a polar scan: beams at or beyond ``max_range_m`` (or flagged ``no_return``)
        clear free space up to ``max_range_m`` and mark no obstacle; beams under
        ``min_range_m`` are ignored.
        """
        r = np.asarray(ranges_m, dtype=np.float64)
        a = np.asarray(angles_rad, dtype=np.float64)
        miss = ~np.isfinite(r) | (r >= max_range_m)
        if no_return is not None:
            miss |= np.asarray(no_return, dtype=bool)
        keep = miss | (r >= min_range_m)
        r_used = np.where(miss, max_range_m, r)[keep]
        a_used = a[keep]
        pts = np.column_stack([r_used * np.cos(a_used), r_used * np.sin(a_used)])
        self.integrate_scan(pose_xyyaw, pts, ~miss[keep])

    def probability(self) -> NDArray[np.float32]:
        """Occupancy probability per cell (0.5 where unknown)."""
        return (1.0 - 1.0 / (1.0 + np.exp(self.log_odds))).astype(np.float32)

    def occupied_mask(self, *, threshold: float = 0.65) -> NDArray[np.bool_]:
        """True where the occupancy probability is at least ``threshold``."""
        l_threshold = math.log(threshold / (1.0 - threshold))
        return self.known & (self.log_odds >= l_threshold)

    def export(self) -> GridExport:
        """The grid as int8 (-1 unknown, 0..100) with origin and resolution."""
        data = np.rint(self.probability() * 100.0).astype(np.int8)
        data[~self.known] = UNKNOWN
        return GridExport(data=data, origin_xy_m=self.origin_xy_m, resolution_m=self.resolution_m)

    def measure_distance_m(
        self,
        start_xy_m: ArrayLike,
        end_xy_m: ArrayLike,
        *,
        threshold: float = 0.65,
    ) -> float | None:
        """Wall-to-wall distance (metres) along the segment start → end, measured on the map.

        Walks from the segment's midpoint towards each end until it meets an occupied cell;
        each wall's position is the centre of its run of occupied samples along the segment,
        so a wall a cell thick or two is measured at its middle. Returns None if either
        direction meets no occupied cell before the segment's end.
        """
        p0 = np.asarray(start_xy_m, dtype=np.float64)
        p1 = np.asarray(end_xy_m, dtype=np.float64)
        length = float(np.hypot(*(p1 - p0)))
        if length <= 0.0 or not (np.all(np.isfinite(p0)) and np.all(np.isfinite(p1))):
            raise GridError("the segment needs two distinct finite end points")
        step = self.resolution_m / 10.0
        t = np.arange(0.0, length + step / 2, step)
        samples = p0 + (p1 - p0)[None, :] * (t / length)[:, None]
        rc = self.world_to_cell(samples)
        rows, cols = self.shape
        inside = (rc[:, 0] >= 0) & (rc[:, 0] < rows) & (rc[:, 1] >= 0) & (rc[:, 1] < cols)
        occ_mask = self.occupied_mask(threshold=threshold)
        occ = np.zeros(len(t), dtype=bool)
        occ[inside] = occ_mask[rc[inside, 0], rc[inside, 1]]
        mid = len(t) // 2
        walls: list[float] = []
        for order in (np.arange(mid, -1, -1), np.arange(mid, len(t))):
            hit_at = np.flatnonzero(occ[order])
            if hit_at.size == 0:
                return None
            first = int(hit_at[0])
            last = first
            while last + 1 < len(order) and occ[order[last + 1]]:
                last += 1
            walls.append(float((t[order[first]] + t[order[last]]) / 2.0))
        return abs(walls[1] - walls[0])
