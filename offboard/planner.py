"""Grid path planner: inflated obstacles, unknown space free, clearance-preferring cost.

Obstacles (occupied cells of the map) are inflated by the robot radius plus a margin with a
Euclidean distance transform; unknown cells count as free, as move_base and Nav2 treat them,
so the robot plans into unexplored space and replans as the map fills in.

The search is Dijkstra (``scipy.sparse.csgraph``, in C) on the 8-connected grid, run coarse
to fine so a 40 m × 40 m map at 5 cm plans in tens of milliseconds: first on a grid of
``coarse_factor``-times larger cells, then at full resolution inside a corridor around the
coarse path (widened, then the whole grid, if the corridor holds no path). The path is then
shortcut where a straight line stays in cells no costlier than the stretch it replaces.
"""

from __future__ import annotations

import enum
import math
import time
import zlib
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from offboard.grid import GridExport, OccupancyGrid

__all__ = [
    "PlanResult",
    "PlanStatus",
    "Planner",
    "PlannerConfig",
    "is_path_blocked",
]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

_SQRT2 = math.sqrt(2.0)
# (d_row, d_col, length in cells) for the 4 "forward" neighbours; edges are undirected.
_EDGE_OFFSETS = ((0, 1, 1.0), (1, 0, 1.0), (1, 1, _SQRT2), (1, -1, _SQRT2))


class PlanStatus(enum.Enum):
    """Outcome of a planning request."""

    OK = "ok"
    START_BLOCKED = "start_blocked"
    GOAL_BLOCKED = "goal_blocked"
    NO_PATH = "no_path"


class PlannerConfig(BaseModel):
    """Planner parameters (metres unless named otherwise)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    robot_radius_m: float = Field(default=0.12, gt=0.0)
    inflation_margin_m: float = Field(default=0.05, ge=0.0, description="added to the robot radius")
    occupied_threshold: int = Field(
        default=65, ge=1, le=100, description="cells at or above: obstacle"
    )
    clearance_weight: float = Field(
        default=4.0, ge=0.0, description="extra cost per cell at the inflation edge, fading to 0"
    )
    clearance_falloff_m: float = Field(
        default=0.4, gt=0.0, description="beyond this past inflation: 0"
    )
    coarse_factor: int = Field(default=4, ge=1, description="1 searches the full grid directly")
    corridor_cells: int = Field(default=3, ge=1, description="corridor half-width in coarse cells")
    shortcut: bool = True

    @property
    def inflation_radius_m(self) -> float:
        """Robot radius plus margin: the planner keeps the path centre this far from obstacles."""
        return self.robot_radius_m + self.inflation_margin_m


@dataclass(frozen=True, slots=True)
class PlanResult:
    """A planning outcome.

    Attributes:
        status: :class:`PlanStatus`.
        reason: human-readable cause when not OK (empty when OK).
        path_xy_m: ``(M, 2)`` waypoints in the map frame from start to goal (empty if not OK).
        length_m: path length.
        plan_time_s: wall-clock time the request took.
    """

    status: PlanStatus
    reason: str
    path_xy_m: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))
    length_m: float = 0.0
    plan_time_s: float = 0.0

    @property
    def ok(self) -> bool:
        """True when a path was found."""
        return self.status is PlanStatus.OK


@dataclass
class _Field:
    """The cost field derived from one grid, cached while the grid does not change."""

    origin_xy_m: tuple[float, float]
    resolution_m: float
    occupied: BoolArray
    clearance_m: FloatArray
    traversable: BoolArray
    cost: FloatArray
    coarse: tuple[BoolArray, FloatArray] | None = None


def _build_field(
    occupied: BoolArray, origin: tuple[float, float], res: float, cfg: PlannerConfig
) -> _Field:
    """Clearance, inflation and cost from the obstacle mask (in place, float64: no copies)."""
    if occupied.any():
        clearance = ndimage.distance_transform_edt(~occupied)
        clearance *= res
    else:
        clearance = np.full(occupied.shape, 1e9)
    traversable = clearance > cfg.inflation_radius_m
    # cost = 1 + w * clip(1 - (clearance - inflation) / falloff, 0, 1)
    cost = clearance - cfg.inflation_radius_m
    cost *= -1.0 / cfg.clearance_falloff_m
    cost += 1.0
    np.clip(cost, 0.0, 1.0, out=cost)
    cost *= cfg.clearance_weight
    cost += 1.0
    return _Field(origin, res, occupied, clearance, traversable, cost)


def _occupied_from(
    grid: GridExport | OccupancyGrid, threshold: int
) -> tuple[BoolArray, tuple[float, float], float]:
    if isinstance(grid, OccupancyGrid):
        return grid.occupied_mask(threshold=threshold / 100.0), grid.origin_xy_m, grid.resolution_m
    # Unknown (-1) is below any threshold, so it counts as free.
    return grid.data >= threshold, grid.origin_xy_m, grid.resolution_m


def _cells_of(xy: FloatArray, origin: tuple[float, float], res: float) -> NDArray[np.int64]:
    col = np.floor((xy[..., 0] - origin[0]) / res)
    row = np.floor((xy[..., 1] - origin[1]) / res)
    return np.stack([row, col], axis=-1).astype(np.int64)


def _line_cells(a_rc: NDArray[np.int64], b_rc: NDArray[np.int64]) -> NDArray[np.int64]:
    n = int(np.max(np.abs(b_rc - a_rc))) * 2 + 1
    t = np.linspace(0.0, 1.0, n)
    return np.rint(a_rc[None, :] + (b_rc - a_rc)[None, :] * t[:, None]).astype(np.int64)


def _grid_graph(
    region: BoolArray, cost: FloatArray, passable: BoolArray
) -> tuple[csr_matrix, NDArray[np.int64]]:
    """Undirected 8-connected graph over ``region & passable``; returns graph and node→flat.

    Edges are built from the node list, so the work is proportional to the region's size,
    not the grid's.
    """
    nodes_mask = region & passable
    rows, cols = nodes_mask.shape
    flat_nodes = np.flatnonzero(nodes_mask)
    node_of = np.full(rows * cols, -1, dtype=np.int64)
    node_of[flat_nodes] = np.arange(flat_nodes.size)
    rr, cc = np.divmod(flat_nodes, cols)
    node_cost = cost.reshape(-1)[flat_nodes]
    src_all: list[NDArray[np.int64]] = []
    dst_all: list[NDArray[np.int64]] = []
    w_all: list[FloatArray] = []
    for dr, dc, length in _EDGE_OFFSETS:
        r2, c2 = rr + dr, cc + dc
        ok = (r2 < rows) & (c2 >= 0) & (c2 < cols)
        idx = np.flatnonzero(ok)
        nb = node_of[r2[idx] * cols + c2[idx]]
        keep = nb >= 0
        idx, nb = idx[keep], nb[keep]
        if dr and dc:
            # No corner cutting: both cells beside a diagonal step must be passable too.
            side = passable[rr[idx] + dr, cc[idx]] & passable[rr[idx], cc[idx] + dc]
            idx, nb = idx[side], nb[side]
        src_all.append(idx)
        dst_all.append(nb)
        w_all.append(length * 0.5 * (node_cost[idx] + node_cost[nb]))
    src = np.concatenate(src_all)
    dst = np.concatenate(dst_all)
    w = np.concatenate(w_all)
    n = flat_nodes.size
    graph = csr_matrix((w, (src, dst)), shape=(n, n))
    return graph, flat_nodes


def _search(
    region: BoolArray,
    cost: FloatArray,
    passable: BoolArray,
    start_rc: tuple[int, int],
    goal_rc: tuple[int, int],
) -> NDArray[np.int64] | None:
    """Cheapest 8-connected cell path from start to goal inside ``region``, or None."""
    cols = region.shape[1]
    graph, flat_nodes = _grid_graph(region, cost, passable)
    start_flat = start_rc[0] * cols + start_rc[1]
    goal_flat = goal_rc[0] * cols + goal_rc[1]
    s = np.searchsorted(flat_nodes, start_flat)
    g = np.searchsorted(flat_nodes, goal_flat)
    if (
        s >= flat_nodes.size
        or flat_nodes[s] != start_flat
        or g >= flat_nodes.size
        or flat_nodes[g] != goal_flat
    ):
        return None
    dist, pred = dijkstra(graph, directed=False, indices=int(s), return_predecessors=True)
    if not np.isfinite(dist[g]):
        return None
    chain = [int(g)]
    while chain[-1] != s:
        chain.append(int(pred[chain[-1]]))
    flat = flat_nodes[np.array(chain[::-1])]
    return np.stack([flat // cols, flat % cols], axis=-1)


class Planner:
    """Plans paths on an occupancy grid; caches the cost field while the grid is unchanged."""

    def __init__(self, config: PlannerConfig | None = None) -> None:
        self.config = config or PlannerConfig()
        self._field: _Field | None = None
        self._field_key: tuple[int, tuple[float, float], tuple[int, ...], float] | None = None

    def _cost_field(self, grid: GridExport | OccupancyGrid) -> _Field:
        cfg = self.config
        occupied, origin, res = _occupied_from(grid, cfg.occupied_threshold)
        # The field depends on the obstacles only, so a checksum of them is a safe cache key.
        key = (zlib.crc32(np.packbits(occupied).tobytes()), origin, occupied.shape, res)
        if self._field is not None and self._field_key == key:
            return self._field
        self._field = _build_field(occupied, origin, res, cfg)
        self._field_key = key
        return self._field

    def plan(
        self, grid: GridExport | OccupancyGrid, start_xy_m: ArrayLike, goal_xy_m: ArrayLike
    ) -> PlanResult:
        """Plan from ``start_xy_m`` to ``goal_xy_m`` (map frame, metres) on ``grid``.

        Points outside the grid are in unknown space, hence free; the search area is the grid
        padded to contain both. Returns a :class:`PlanResult`; never raises on an
        unreachable goal.
        """
        t0 = time.perf_counter()
        cfg = self.config
        start = np.asarray(start_xy_m, dtype=np.float64).reshape(2)
        goal = np.asarray(goal_xy_m, dtype=np.float64).reshape(2)
        if not (np.all(np.isfinite(start)) and np.all(np.isfinite(goal))):
            return PlanResult(
                PlanStatus.NO_PATH,
                "start or goal is not finite",
                plan_time_s=time.perf_counter() - t0,
            )
        fld = self._padded_field(self._cost_field(grid), start, goal)
        res = fld.resolution_m
        s_rc = tuple(int(v) for v in _cells_of(start, fld.origin_xy_m, res))
        g_rc = tuple(int(v) for v in _cells_of(goal, fld.origin_xy_m, res))
        start_clear = float(fld.clearance_m[s_rc])
        goal_clear = float(fld.clearance_m[g_rc])
        if start_clear < cfg.robot_radius_m:
            return PlanResult(
                PlanStatus.START_BLOCKED,
                f"start ({start[0]:.2f}, {start[1]:.2f}) is {start_clear:.2f} m from an "
                f"obstacle, inside the robot radius {cfg.robot_radius_m:.2f} m",
                plan_time_s=time.perf_counter() - t0,
            )
        if goal_clear <= cfg.inflation_radius_m:
            return PlanResult(
                PlanStatus.GOAL_BLOCKED,
                f"goal ({goal[0]:.2f}, {goal[1]:.2f}) is {goal_clear:.2f} m from an obstacle, "
                f"inside the inflation radius {cfg.inflation_radius_m:.2f} m",
                plan_time_s=time.perf_counter() - t0,
            )
        passable = fld.traversable
        if start_clear <= cfg.inflation_radius_m:
            passable = passable.copy()
            # A start inside the inflation (but clear of the robot radius) may leave it: open
            # the cells within twice the inflation radius that are clear of the robot radius.
            reach = 2.0 * cfg.inflation_radius_m / res
            r0, c0 = s_rc
            lo_r, lo_c = max(0, r0 - math.ceil(reach)), max(0, c0 - math.ceil(reach))
            hi_r = min(passable.shape[0], r0 + math.ceil(reach) + 1)
            hi_c = min(passable.shape[1], c0 + math.ceil(reach) + 1)
            rr, cc = np.ogrid[lo_r:hi_r, lo_c:hi_c]
            near = (rr - r0) ** 2 + (cc - c0) ** 2 <= reach**2
            window = (slice(lo_r, hi_r), slice(lo_c, hi_c))
            passable[window] |= near & (fld.clearance_m[window] >= cfg.robot_radius_m)
        cells = self._coarse_to_fine(fld, passable, s_rc, g_rc)
        if cells is None:
            return PlanResult(
                PlanStatus.NO_PATH,
                f"no path clear of the {cfg.inflation_radius_m:.2f} m inflation from "
                f"({start[0]:.2f}, {start[1]:.2f}) to ({goal[0]:.2f}, {goal[1]:.2f})",
                plan_time_s=time.perf_counter() - t0,
            )
        if cfg.shortcut:
            cells = self._shortcut(cells, fld.cost, passable)
        path = np.column_stack(
            [
                fld.origin_xy_m[0] + (cells[:, 1] + 0.5) * res,
                fld.origin_xy_m[1] + (cells[:, 0] + 0.5) * res,
            ]
        )
        path[0], path[-1] = start, goal
        length = float(np.sum(np.hypot(*np.diff(path, axis=0).T))) if len(path) > 1 else 0.0
        return PlanResult(PlanStatus.OK, "", path, length, time.perf_counter() - t0)

    def _padded_field(self, fld: _Field, start: FloatArray, goal: FloatArray) -> _Field:
        res = fld.resolution_m
        rows, cols = fld.occupied.shape
        pad_m = 2.0 * self.config.inflation_radius_m + res
        lo = np.minimum(start, goal) - pad_m
        hi = np.maximum(start, goal) + pad_m
        ox, oy = fld.origin_xy_m
        left = max(0, math.ceil((ox - lo[0]) / res))
        bottom = max(0, math.ceil((oy - lo[1]) / res))
        right = max(0, math.ceil((hi[0] - (ox + cols * res)) / res))
        top = max(0, math.ceil((hi[1] - (oy + rows * res)) / res))
        if not (left or bottom or right or top):
            return fld
        pads = ((bottom, top), (left, right))
        # The padding is unknown space: free. Its clearance is recomputed from the obstacles.
        occupied = np.pad(fld.occupied, pads, constant_values=False)
        return _build_field(occupied, (ox - left * res, oy - bottom * res), res, self.config)

    def _coarse_to_fine(
        self,
        fld: _Field,
        passable: BoolArray,
        s_rc: tuple[int, ...],
        g_rc: tuple[int, ...],
    ) -> NDArray[np.int64] | None:
        cfg = self.config
        f = cfg.coarse_factor
        rows, cols = passable.shape
        full: BoolArray = np.ones(passable.shape, dtype=bool)
        if f == 1 or min(rows, cols) < 4 * f:
            return _search(full, fld.cost, passable, (s_rc[0], s_rc[1]), (g_rc[0], g_rc[1]))
        cr, cc = math.ceil(rows / f), math.ceil(cols / f)
        if passable is fld.traversable and fld.coarse is not None:
            coarse_pass, coarse_cost = fld.coarse
        else:
            coarse_pass, coarse_cost = self._coarsen(passable, fld.cost, f)
            if passable is fld.traversable:
                fld.coarse = (coarse_pass, coarse_cost)
        cs = (s_rc[0] // f, s_rc[1] // f)
        cg = (g_rc[0] // f, g_rc[1] // f)
        coarse = _search(np.ones_like(coarse_pass), coarse_cost, coarse_pass, cs, cg)
        if coarse is None:
            return None
        for width in (cfg.corridor_cells, 3 * cfg.corridor_cells):
            corridor_c = np.zeros((cr, cc), dtype=bool)
            corridor_c[coarse[:, 0], coarse[:, 1]] = True
            corridor_c = ndimage.binary_dilation(
                corridor_c, structure=np.ones((3, 3), bool), iterations=width
            )
            corridor = np.repeat(np.repeat(corridor_c, f, axis=0), f, axis=1)[:rows, :cols]
            cells = _search(corridor, fld.cost, passable, (s_rc[0], s_rc[1]), (g_rc[0], g_rc[1]))
            if cells is not None:
                return cells
        return _search(full, fld.cost, passable, (s_rc[0], s_rc[1]), (g_rc[0], g_rc[1]))

    @staticmethod
    def _coarsen(passable: BoolArray, cost: FloatArray, f: int) -> tuple[BoolArray, FloatArray]:
        rows, cols = passable.shape
        cr, cc = math.ceil(rows / f), math.ceil(cols / f)
        pad = ((0, cr * f - rows), (0, cc * f - cols))
        if pad != ((0, 0), (0, 0)):
            passable = np.pad(passable, pad, constant_values=False)
            cost = np.pad(cost, pad, mode="edge")
        # Block reductions as f² strided views combined in place: several times faster than
        # reducing a (cr, f, cc, f) reshape over its inner axes.
        # Optimistic coarse grid: a coarse cell is passable if any fine cell in it is; the
        # fine search inside the corridor decides for real.
        coarse_pass: BoolArray = passable[::f, ::f].copy()
        # Impassable cells carry the highest cost, so a block's minimum is a passable cell's.
        coarse_cost: FloatArray = cost[::f, ::f].copy()
        for dr in range(f):
            for dc in range(f):
                if dr or dc:
                    np.logical_or(coarse_pass, passable[dr::f, dc::f], out=coarse_pass)
                    np.minimum(coarse_cost, cost[dr::f, dc::f], out=coarse_cost)
        return coarse_pass, coarse_cost

    @staticmethod
    def _shortcut(
        cells: NDArray[np.int64], cost: FloatArray, passable: BoolArray
    ) -> NDArray[np.int64]:
        """Greedy line-of-sight shortcutting that never raises the worst cost crossed."""
        if len(cells) <= 2:
            return cells
        cell_cost = cost[cells[:, 0], cells[:, 1]]
        keep = [0]
        anchor = 0
        n = len(cells)
        while anchor < n - 1:
            best = anchor + 1
            worst = float(cell_cost[best])
            j = anchor + 2
            while j < n:
                worst = max(worst, float(cell_cost[j]))
                line = _line_cells(cells[anchor], cells[j])
                if not passable[line[:, 0], line[:, 1]].all():
                    break
                if float(cost[line[:, 0], line[:, 1]].max()) > worst + 1e-6:
                    break
                best = j
                # Probe farther in growing strides: paths are long, most lines are clear.
                j += 1 + (j - anchor) // 4
            keep.append(best)
            anchor = best
        return cells[np.array(keep)]


def is_path_blocked(
    path_xy_m: ArrayLike,
    grid: GridExport | OccupancyGrid,
    *,
    clearance_m: float = 0.12,
    occupied_threshold: int = 65,
    from_index: int = 0,
    lookahead_m: float | None = None,
) -> bool:
    """True if the path (from waypoint ``from_index`` on, for ``lookahead_m`` if given) passes
    within ``clearance_m`` (metres, e.g. the robot radius) of an occupied cell.

    Unknown cells and cells outside the grid are free. Cost: proportional to the path length
    times the disk of ``clearance_m``; no distance transform of the whole grid.
    """
    occupied, origin, res = _occupied_from(grid, occupied_threshold)
    path = np.asarray(path_xy_m, dtype=np.float64)[from_index:]
    if len(path) == 0:
        return False
    if len(path) == 1:
        samples = path
    else:
        seg = np.diff(path, axis=0)
        seg_len = np.hypot(seg[:, 0], seg[:, 1])
        dist = np.concatenate([[0.0], np.cumsum(seg_len)])
        end = dist[-1] if lookahead_m is None else min(dist[-1], lookahead_m)
        t = np.arange(0.0, end + res / 4, res / 2)
        samples = np.column_stack([np.interp(t, dist, path[:, 0]), np.interp(t, dist, path[:, 1])])
    reach = math.ceil(clearance_m / res)
    dr, dc = np.mgrid[-reach : reach + 1, -reach : reach + 1]
    # Cell centres within clearance, allowing half a cell for the sample's place in its cell.
    disk = (dr * dr + dc * dc) * res * res <= (clearance_m + res / 2) ** 2
    offsets = np.stack([dr[disk], dc[disk]], axis=-1)
    rc = _cells_of(samples, origin, res)
    probe = (rc[:, None, :] + offsets[None, :, :]).reshape(-1, 2)
    rows, cols = occupied.shape
    inside = (probe[:, 0] >= 0) & (probe[:, 0] < rows) & (probe[:, 1] >= 0) & (probe[:, 1] < cols)
    probe = probe[inside]
    return bool(occupied[probe[:, 0], probe[:, 1]].any())
