"""Grid path planner: inflated obstacles, unknown space free, clearance-preferring cost.

Obstacles (occupied cells of the map) are inflated by the robot radius plus a margin; unknown
cells count as free, as move_base and Nav2 treat them, so the robot plans into unexplored
space and replans as the map fills in. Clearance comes from a Euclidean distance transform
windowed to the inflation radius plus the clearance falloff (exact there, which is all the
cost needs), so building the field costs a few passes over the grid, not a full transform.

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

from offboard.grid import GridExport, GridMap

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
# (d_row, d_col, length in cells) of the 8 neighbours, in row-major order.
_NEIGHBOURS = tuple(
    (dr, dc, _SQRT2 if dr and dc else 1.0)
    for dr in (-1, 0, 1)
    for dc in (-1, 0, 1)
    if dr or dc
)


#: Shortcut probes whose lines are sampled and tested together.
_SHORTCUT_BATCH = 8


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
    """The cost field derived from one grid, cached while the grid does not change.

    ``dist2`` is the squared distance (cells²) to the nearest obstacle, exact up to the
    inflation radius plus the falloff (see :func:`_capped_squared_distance`). Cost and
    clearance are functions of it, looked up in ``lut_cost`` and ``lut_clear_m`` where they
    are needed (nodes of a search, cells of a line), never materialised for the whole grid.
    """

    origin_xy_m: tuple[float, float]
    resolution_m: float
    occupied: BoolArray
    dist2: NDArray[np.integer]
    traversable: BoolArray
    lut_cost: FloatArray
    lut_clear_m: FloatArray
    coarse: tuple[BoolArray, NDArray[np.integer]] | None = None

    def clearance_m(self, index: tuple[int, int] | tuple[slice, slice]) -> FloatArray:
        """Clearance (m) of one cell or a window of cells."""
        return np.asarray(self.lut_clear_m[self.dist2[index]])


def _capped_squared_distance(occupied: BoolArray, cap: int) -> NDArray[np.integer]:
    """Squared distance (cells²) from each cell centre to the nearest occupied one, exact up
    to ``cap`` cells; beyond it some value above ``cap²``.

    The two passes of an exact Euclidean distance transform, windowed: the distance along
    each row to the nearest obstacle (two running max-accumulations), then, per cell, the
    minimum of ``k² + row_distance²`` over the rows ``k = -cap .. cap`` away. The window is
    what makes it fast: the planner needs clearance only up to the inflation radius plus the
    clearance falloff (a dozen cells), not across the whole map.
    """
    rows, cols = occupied.shape
    far = cap + 1
    pos = np.arange(cols, dtype=np.int32)
    never = np.int32(-far - cols)
    left = np.where(occupied, pos, never)
    np.maximum.accumulate(left, axis=1, out=left)
    np.subtract(pos, left, out=left)
    right = np.where(occupied[:, ::-1], pos, never)
    np.maximum.accumulate(right, axis=1, out=right)
    np.subtract(pos, right, out=right)
    row_d = np.minimum(left, right[:, ::-1])
    np.minimum(row_d, far, out=row_d)
    # (cap + 1)² + cap² must fit: int32 always does; int16 halves the memory traffic.
    small = 2 * far * far < np.iinfo(np.int16).max
    row_d2: NDArray[np.integer] = np.square(row_d).astype(np.int16 if small else np.int32)
    d2: NDArray[np.integer] = row_d2.copy()
    tmp = np.empty_like(row_d2)
    for k in range(1, min(cap, rows - 1) + 1):
        kk = row_d2.dtype.type(k * k)
        t = tmp[: rows - k]
        np.add(row_d2[:-k], kk, out=t)
        np.minimum(d2[k:], t, out=d2[k:])
        np.add(row_d2[k:], kk, out=t)
        np.minimum(d2[:-k], t, out=d2[:-k])
    return d2


def _build_field(
    occupied: BoolArray, origin: tuple[float, float], res: float, cfg: PlannerConfig
) -> _Field:
    """Clearance, inflation and cost from the obstacle mask.

    Clearance is exact up to the inflation radius plus the falloff (where cost and
    traversability depend on it) and a lower bound above that beyond; cost and clearance
    come from lookup tables indexed by the squared cell distance.
    """
    cap = math.ceil((cfg.inflation_radius_m + cfg.clearance_falloff_m) / res)
    # Per squared cell distance: clearance in metres, then the cost it gives.
    lut_clear = np.sqrt(np.arange(2 * (cap + 1) ** 2 + 1, dtype=np.float64)) * res
    # cost = 1 + w * clip(1 - (clearance - inflation) / falloff, 0, 1)
    lut_cost = 1.0 + cfg.clearance_weight * np.clip(
        1.0 - (lut_clear - cfg.inflation_radius_m) / cfg.clearance_falloff_m, 0.0, 1.0
    )
    if occupied.any():
        d2 = _capped_squared_distance(occupied, cap)
    else:
        d2 = np.full(occupied.shape, len(lut_clear) - 1, dtype=np.int16)
    # Clearance > inflation, as an integer test on d2: the first table entry past it.
    first_clear = int(np.searchsorted(lut_clear, cfg.inflation_radius_m, side="right"))
    traversable = d2 >= first_clear
    return _Field(origin, res, occupied, d2, traversable, lut_cost, lut_clear)


def _occupied_from(
    grid: GridExport | GridMap, threshold: int
) -> tuple[BoolArray, tuple[float, float], float]:
    if isinstance(grid, GridMap):
        return grid.occupied_mask(threshold=threshold / 100.0), grid.origin_xy_m, grid.resolution_m
    # Unknown (-1) is below any threshold, so it counts as free.
    return grid.data >= threshold, grid.origin_xy_m, grid.resolution_m


def _cells_of(xy: FloatArray, origin: tuple[float, float], res: float) -> NDArray[np.int64]:
    col = np.floor((xy[..., 0] - origin[0]) / res)
    row = np.floor((xy[..., 1] - origin[1]) / res)
    return np.stack([row, col], axis=-1).astype(np.int64)


def _grid_graph(
    region: BoolArray, dist2: NDArray[np.integer], lut_cost: FloatArray, passable: BoolArray
) -> tuple[csr_matrix, NDArray[np.int64]]:
    """Directed 8-connected graph over ``region & passable``; returns graph and node→flat.

    Both directions of every edge are stored (same weight), so the search needs no
    transpose, and the CSR arrays are written directly: node i's neighbours are row i of an
    ``(n, 8)`` table in row-major neighbour order, so no sort is needed. The work is
    proportional to the region's size, not the grid's.
    """
    nodes_mask = region & passable
    rows, cols = nodes_mask.shape
    flat_nodes = np.flatnonzero(nodes_mask)
    n = flat_nodes.size
    # Node numbers and passability on the grid padded by one cell (no node, not passable):
    # a neighbour's padded flat index is the node's plus a constant, so every neighbour
    # lookup is one gather, with no bounds test.
    width = cols + 2
    node_of = np.full((rows + 2) * width, -1, dtype=np.int32)
    rr, cc = np.divmod(flat_nodes, cols)
    padded = (rr + 1) * width + (cc + 1)
    node_of[padded] = np.arange(n, dtype=np.int32)
    pass_pad = np.zeros((rows + 2, width), dtype=bool)
    pass_pad[1:-1, 1:-1] = passable
    pass_flat = pass_pad.reshape(-1)
    node_cost = lut_cost[dist2.reshape(-1)[flat_nodes]]
    neighbour = np.empty((n, len(_NEIGHBOURS)), dtype=np.int32)
    weight = np.empty((n, len(_NEIGHBOURS)), dtype=np.float64)
    for j, (dr, dc, length) in enumerate(_NEIGHBOURS):
        nb = node_of[padded + (dr * width + dc)]
        if dr and dc:
            # No corner cutting: both cells beside a diagonal step must be passable too.
            nb[~(pass_flat[padded + dr * width] & pass_flat[padded + dc])] = -1
        neighbour[:, j] = nb
        weight[:, j] = node_cost[nb]
        weight[:, j] += node_cost
        weight[:, j] *= 0.5 * length
    valid = neighbour >= 0
    indptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(valid.sum(axis=1), out=indptr[1:])
    graph = csr_matrix((weight[valid], neighbour[valid], indptr), shape=(n, n))
    return graph, flat_nodes


def _search(
    region: BoolArray,
    dist2: NDArray[np.integer],
    lut_cost: FloatArray,
    passable: BoolArray,
    start_rc: tuple[int, int],
    goal_rc: tuple[int, int],
) -> NDArray[np.int64] | None:
    """Cheapest 8-connected cell path from start to goal inside ``region``, or None."""
    cols = region.shape[1]
    graph, flat_nodes = _grid_graph(region, dist2, lut_cost, passable)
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
    dist, pred = dijkstra(graph, directed=True, indices=int(s), return_predecessors=True)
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

    def _cost_field(self, grid: GridExport | GridMap) -> _Field:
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
        self, grid: GridExport | GridMap, start_xy_m: ArrayLike, goal_xy_m: ArrayLike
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
        start_clear = float(fld.clearance_m((s_rc[0], s_rc[1])))
        goal_clear = float(fld.clearance_m((g_rc[0], g_rc[1])))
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
            passable[window] |= near & (fld.clearance_m(window) >= cfg.robot_radius_m)
        cells = self._coarse_to_fine(fld, passable, s_rc, g_rc)
        if cells is None:
            return PlanResult(
                PlanStatus.NO_PATH,
                f"no path clear of the {cfg.inflation_radius_m:.2f} m inflation from "
                f"({start[0]:.2f}, {start[1]:.2f}) to ({goal[0]:.2f}, {goal[1]:.2f})",
                plan_time_s=time.perf_counter() - t0,
            )
        if cfg.shortcut:
            cells = self._shortcut(cells, fld.dist2, fld.lut_cost, passable)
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
            return _search(full, fld.dist2, fld.lut_cost, passable, (s_rc[0], s_rc[1]), (g_rc[0], g_rc[1]))
        cr, cc = math.ceil(rows / f), math.ceil(cols / f)
        if passable is fld.traversable and fld.coarse is not None:
            coarse_pass, coarse_d2 = fld.coarse
        else:
            coarse_pass, coarse_d2 = self._coarsen(passable, fld.dist2, f)
            if passable is fld.traversable:
                fld.coarse = (coarse_pass, coarse_d2)
        cs = (s_rc[0] // f, s_rc[1] // f)
        cg = (g_rc[0] // f, g_rc[1] // f)
        coarse = _search(np.ones_like(coarse_pass), coarse_d2, fld.lut_cost, coarse_pass, cs, cg)
        if coarse is None:
            return None
        for width in (cfg.corridor_cells, 3 * cfg.corridor_cells):
            corridor_c = np.zeros((cr, cc), dtype=bool)
            corridor_c[coarse[:, 0], coarse[:, 1]] = True
            corridor_c = ndimage.binary_dilation(
                corridor_c, structure=np.ones((3, 3), bool), iterations=width
            )
            corridor = np.repeat(np.repeat(corridor_c, f, axis=0), f, axis=1)[:rows, :cols]
            cells = _search(
                corridor, fld.dist2, fld.lut_cost, passable, (s_rc[0], s_rc[1]), (g_rc[0], g_rc[1])
            )
            if cells is not None:
                return cells
        return _search(full, fld.dist2, fld.lut_cost, passable, (s_rc[0], s_rc[1]), (g_rc[0], g_rc[1]))

    @staticmethod
    def _coarsen(
        passable: BoolArray, dist2: NDArray[np.integer], f: int
    ) -> tuple[BoolArray, NDArray[np.integer]]:
        rows, cols = passable.shape
        cr, cc = math.ceil(rows / f), math.ceil(cols / f)
        pad = ((0, cr * f - rows), (0, cc * f - cols))
        if pad != ((0, 0), (0, 0)):
            passable = np.pad(passable, pad, constant_values=False)
            dist2 = np.pad(dist2, pad, mode="edge")
        # Block reductions as f² strided views combined in place: several times faster than
        # reducing a (cr, f, cc, f) reshape over its inner axes.
        # Optimistic coarse grid: a coarse cell is passable if any fine cell in it is; the
        # fine search inside the corridor decides for real.
        coarse_pass: BoolArray = passable[::f, ::f].copy()
        # Cost falls as the distance grows, so a block's cheapest cell is its farthest from
        # obstacles; impassable cells are the nearest, so a block's maximum is a passable
        # cell's.
        coarse_d2 = dist2[::f, ::f].copy()
        for dr in range(f):
            for dc in range(f):
                if dr or dc:
                    np.logical_or(coarse_pass, passable[dr::f, dc::f], out=coarse_pass)
                    np.maximum(coarse_d2, dist2[dr::f, dc::f], out=coarse_d2)
        return coarse_pass, coarse_d2

    @staticmethod
    def _shortcut(
        cells: NDArray[np.int64],
        dist2: NDArray[np.integer],
        lut_cost: FloatArray,
        passable: BoolArray,
    ) -> NDArray[np.int64]:
        """Greedy line-of-sight shortcutting that never raises the worst cost crossed.

        From each kept cell it probes cells farther along the path in growing strides and
        keeps the last one before the first probe whose straight line leaves the passable
        cells or crosses a cell costlier than the worst probed so far. The probes are tested
        a batch at a time, all their lines sampled at once.
        """
        if len(cells) <= 2:
            return cells
        cell_cost = lut_cost[dist2[cells[:, 0], cells[:, 1]]]
        keep = [0]
        anchor = 0
        n = len(cells)
        while anchor < n - 1:
            # Probe farther in growing strides: paths are long, most lines are clear.
            probes: list[int] = []
            j = anchor + 2
            while j < n:
                probes.append(j)
                j += 1 + (j - anchor) // 4
            best = anchor + 1
            worst = float(cell_cost[best])
            for lo in range(0, len(probes), _SHORTCUT_BATCH):
                batch = np.asarray(probes[lo : lo + _SHORTCUT_BATCH])
                ok, line_cost = _lines_from(cells[anchor], cells[batch], dist2, lut_cost,
                                            passable)
                worst_at = np.maximum(worst, np.maximum.accumulate(cell_cost[batch]))
                good = ok & (line_cost <= worst_at + 1e-6)
                bad = np.flatnonzero(~good)
                if bad.size:
                    if bad[0] > 0:
                        best = int(batch[bad[0] - 1])
                    break
                best = int(batch[-1])
                worst = float(worst_at[-1])
            keep.append(best)
            anchor = best
        return cells[np.array(keep)]


def _lines_from(
    a_rc: NDArray[np.int64],
    b_rc: NDArray[np.int64],
    dist2: NDArray[np.integer],
    lut_cost: FloatArray,
    passable: BoolArray,
) -> tuple[BoolArray, FloatArray]:
    """For the straight lines from cell ``a_rc`` to each of ``b_rc`` ``(m, 2)``: whether
    all their cells are passable, and the highest cost they cross. A line is sampled at
    twice its Chebyshev length in cells, rounded to cells."""
    steps = np.max(np.abs(b_rc - a_rc), axis=1) * 2
    counts = steps + 1
    line = np.repeat(np.arange(len(b_rc)), counts)
    first = np.cumsum(counts) - counts
    k = np.arange(int(counts.sum())) - np.repeat(first, counts)
    t = k / np.maximum(steps, 1)[line]
    pts = np.rint(a_rc[None, :] + (b_rc - a_rc)[line] * t[:, None]).astype(np.int64)
    ok = np.logical_and.reduceat(passable[pts[:, 0], pts[:, 1]], first)
    nearest = np.minimum.reduceat(dist2[pts[:, 0], pts[:, 1]], first)
    return ok, lut_cost[nearest]


def is_path_blocked(
    path_xy_m: ArrayLike,
    grid: GridExport | GridMap,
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
