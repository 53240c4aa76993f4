"""The global path on the static map and the subgoal on it (docs/ARCHITECTURE.md "The world").

`OccupancyGrid.from_walls` rasterises the wall segments and inflates them by the robot radius (a Euclidean
distance transform). `GlobalPlanner` searches the free cells, 8-connected (a diagonal move needs both cells
beside it free), with edges weighted by length times a soft cost that rises near the inflated walls, so the
path keeps some clearance. One Dijkstra run from the goal (scipy.sparse.csgraph) gives the cost-to-go of every
cell, cached per goal, so replanning from any start is a walk down the predecessor tree. The grid path is then
shortcut (string pulling within a window, never through occupied cells or nearer the walls than the grid path
went) and resampled at the grid resolution. `subgoal_on_path` gives the point a lookahead distance ahead.

Grid arrays are indexed [ix, iy] (x first); cell (ix, iy) covers [x0 + ix r, x0 + (ix + 1) r) x [...) in y.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from crowdfm.errors import ConfigError, CrowdFMError, ScenarioError, check_finite
from crowdfm.sim.scenario import MAX_GRID_CELLS, MAX_WALLS

MAX_WALL_SAMPLES = 100_000_000
"""points sampled along the walls to rasterise them (4 per cell crossed): ~2,500 km of wall at 0.1 m"""
_SAMPLE_CHUNK = 1 << 20
"""wall samples rasterised at once (bounds the memory)"""


def _point(name: str, value) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (2,):
        raise CrowdFMError(f"{name} must have shape (2,), got {arr.shape}")
    check_finite(name, arr)
    return arr


def _grid_bounds(bounds, resolution: float, inflation: float) -> tuple[float, float, float, float]:
    """Check a grid's resolution, inflation and bounds (xmin, ymin, xmax, ymax); the bounds as floats."""
    if not (np.isfinite(resolution) and resolution > 0):
        raise ConfigError(f"resolution must be a positive number of metres, got {resolution!r}")
    if not (np.isfinite(inflation) and inflation >= 0):
        raise ConfigError(f"inflation must be a finite number >= 0, got {inflation!r}")
    xmin, ymin, xmax, ymax = (float(b) for b in np.asarray(bounds, dtype=np.float64).reshape(4))
    if not (np.isfinite([xmin, ymin, xmax, ymax]).all() and xmax > xmin and ymax > ymin):
        raise ScenarioError(f"bounds must be finite (xmin, ymin, xmax, ymax) with max > min, got {bounds!r}")
    return xmin, ymin, xmax, ymax


@dataclass(frozen=True, eq=False)
class OccupancyGrid:
    distance: np.ndarray
    """(nx, ny) distance from each cell centre to the nearest wall cell's centre, m (inf without walls)"""
    origin: tuple[float, float]
    """world position (xmin, ymin) of the grid's lower-left corner"""
    resolution: float
    """cell side, m"""
    inflation: float
    """cells with `distance` <= inflation are occupied (the robot radius)"""

    def __post_init__(self):
        if np.ndim(self.distance) != 2 or min(np.shape(self.distance)) < 1:
            raise ConfigError(f"OccupancyGrid.distance must be a non-empty (nx, ny) array, "
                              f"got shape {np.shape(self.distance)}")
        if not (np.isfinite(self.resolution) and self.resolution > 0):
            raise ConfigError(f"OccupancyGrid.resolution must be a positive number of metres, got {self.resolution!r}")
        if not (np.isfinite(self.inflation) and self.inflation >= 0):
            raise ConfigError(f"OccupancyGrid.inflation must be a finite number >= 0, got {self.inflation!r}")

    @classmethod
    def from_walls(cls, walls, bounds, resolution: float = 0.1, inflation: float = 0.3) -> "OccupancyGrid":
        """Rasterise `walls` (W, 4) [x1, y1, x2, y2] over `bounds` (xmin, ymin, xmax, ymax)."""
        xmin, ymin, xmax, ymax = _grid_bounds(bounds, resolution, inflation)
        walls = np.asarray(walls, dtype=np.float64)
        walls = walls.reshape(0, 4) if walls.size == 0 else walls
        if walls.ndim != 2 or walls.shape[1] != 4:
            raise ScenarioError(f"walls must have shape (W, 4) [x1, y1, x2, y2], got {walls.shape}")
        check_finite("walls", walls)
        if len(walls) > MAX_WALLS:
            raise ScenarioError(f"{len(walls)} wall segments are over the limit of {MAX_WALLS}")
        size = np.ceil(np.array([xmax - xmin, ymax - ymin]) / resolution)  # float: no overflow before the check
        if not size.prod() <= MAX_GRID_CELLS:
            raise ScenarioError(
                f"occupancy grid of {size[0]:.3g} x {size[1]:.3g} cells ({xmax - xmin:.3g} m x {ymax - ymin:.3g} m "
                f"at {resolution:g} m) is over the limit of {MAX_GRID_CELLS} cells"
            )
        shape = (int(size[0]), int(size[1]))

        # sample each segment every resolution / 4 (both ends included) and mark the cells hit
        length = np.hypot(walls[:, 2] - walls[:, 0], walls[:, 3] - walls[:, 1])  # (W,)
        samples = np.ceil(length / (resolution / 4)) + 1  # (W,) float: no overflow before the check
        if not samples.sum() <= MAX_WALL_SAMPLES:
            raise ScenarioError(
                f"walls of {length.sum():.3g} m in all need {samples.sum():.3g} samples at {resolution:g} m, "
                f"over the limit of {MAX_WALL_SAMPLES}"
            )
        n = samples.astype(np.int64)  # (W,) samples per wall
        first = np.cumsum(n) - n  # (W,) index of each wall's first sample
        wall_cells = np.zeros(shape, dtype=bool)
        for s0 in range(0, int(n.sum()), _SAMPLE_CHUNK):
            k = np.arange(s0, min(s0 + _SAMPLE_CHUNK, int(n.sum())))  # (S,) sample indices
            w = np.searchsorted(first, k, side="right") - 1  # (S,) their walls
            frac = (k - first[w]) / np.maximum(n[w] - 1, 1)
            p1, p2 = walls[w, :2], walls[w, 2:]  # (S, 2)
            cells = np.floor((p1 + frac[:, None] * (p2 - p1) - [xmin, ymin]) / resolution).astype(np.int64)
            inside = np.all((cells >= 0) & (cells < shape), axis=1)
            wall_cells[cells[inside, 0], cells[inside, 1]] = True
        return cls._from_wall_cells(wall_cells, (xmin, ymin), resolution, inflation)

    @classmethod
    def from_points(cls, points, bounds, resolution: float = 0.1, inflation: float = 0.3) -> "OccupancyGrid":
        """The cells of `bounds` (xmin, ymin, xmax, ymax) holding any of `points` (P, 2) are walls (points
        outside the bounds are dropped): a scan's returns as a map (planner "cohan"'s local costmap)."""
        xmin, ymin, xmax, ymax = _grid_bounds(bounds, resolution, inflation)
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        check_finite("points", points)
        size = np.ceil(np.array([xmax - xmin, ymax - ymin]) / resolution)
        if not size.prod() <= MAX_GRID_CELLS:
            raise ScenarioError(f"occupancy grid of {size[0]:.3g} x {size[1]:.3g} cells is over the limit of "
                                f"{MAX_GRID_CELLS} cells")
        shape = (int(size[0]), int(size[1]))
        cells = np.floor((points - [xmin, ymin]) / resolution).astype(np.int64)  # (P, 2)
        inside = np.all((cells >= 0) & (cells < shape), axis=1)
        wall_cells = np.zeros(shape, dtype=bool)
        wall_cells[cells[inside, 0], cells[inside, 1]] = True
        return cls._from_wall_cells(wall_cells, (xmin, ymin), resolution, inflation)

    @classmethod
    def _from_wall_cells(cls, wall_cells: np.ndarray, origin, resolution: float, inflation: float) -> "OccupancyGrid":
        """The grid of the wall cells (nx, ny) bool: each cell's distance to the nearest wall cell's centre."""
        if wall_cells.any():
            distance = ndimage.distance_transform_edt(~wall_cells, sampling=resolution)
        else:
            distance = np.full(wall_cells.shape, np.inf)
        return cls(distance=distance, origin=(float(origin[0]), float(origin[1])), resolution=float(resolution),
                   inflation=float(inflation))

    @property
    def shape(self) -> tuple[int, int]:
        return self.distance.shape

    @cached_property
    def occupied(self) -> np.ndarray:
        """(nx, ny) bool: within the inflation radius of a wall."""
        return self.distance <= self.inflation

    def cell_of(self, xy) -> np.ndarray:
        """World positions (..., 2) -> cell indices (..., 2) int64, clipped to the grid."""
        cells = np.floor((np.asarray(xy, dtype=np.float64) - self.origin) / self.resolution).astype(np.int64)
        return np.clip(cells, 0, np.array(self.shape) - 1)

    def centre_of(self, cells) -> np.ndarray:
        """Cell indices (..., 2) -> world positions (..., 2) of the cell centres."""
        return np.asarray(self.origin) + (np.asarray(cells) + 0.5) * self.resolution


@dataclass(frozen=True)
class GlobalPlannerConfig:
    margin: float = 0.5
    """distance beyond the inflation radius over which the soft obstacle cost fades to zero, m"""
    margin_cost: float = 2.0
    """extra cost per metre at the inflation edge (1 = moving there costs double); 0 = plain shortest path"""
    shortcut: bool = True
    """shortcut the grid path (string pulling) and resample it at the grid resolution"""
    shortcut_window: int = 40
    """how many grid-path cells ahead a shortcut may reach"""
    cache_size: int = 8
    """how many goals' cost-to-go fields to keep"""

    def __post_init__(self):
        if not (np.isfinite(self.margin) and self.margin > 0):
            raise ConfigError(f"GlobalPlannerConfig.margin must be a positive number, got {self.margin!r}")
        if not (np.isfinite(self.margin_cost) and self.margin_cost >= 0):
            raise ConfigError(f"GlobalPlannerConfig.margin_cost must be a finite number >= 0, got {self.margin_cost!r}")
        for name in ("shortcut_window", "cache_size"):
            v = getattr(self, name)
            if not (isinstance(v, (int, np.integer)) and v >= 1):
                raise ConfigError(f"GlobalPlannerConfig.{name} must be an integer >= 1, got {v!r}")


class GlobalPlanner:
    """Shortest paths on an `OccupancyGrid`; `plan(start, goal) -> (L, 2)` world frame."""

    def __init__(self, grid: OccupancyGrid, config: GlobalPlannerConfig = GlobalPlannerConfig()):
        self.grid = grid
        self.config = config
        free = ~grid.occupied  # (nx, ny)
        if not free.any():
            raise ScenarioError(f"the occupancy grid {grid.shape} has no free cell (inflation {grid.inflation} m)")
        margin = np.clip(1.0 - (grid.distance - grid.inflation) / config.margin, 0.0, 1.0)
        self.cell_cost = 1.0 + config.margin_cost * margin
        """(nx, ny) cost per metre of moving through each cell"""
        self._blocked_cost = np.where(free, self.cell_cost, np.inf).ravel()  # (nx * ny,) inf where occupied
        self.graph = self._graph(free)
        # for every cell, the indices of the nearest free cell (itself when free)
        self._nearest_free = ndimage.distance_transform_edt(~free, return_distances=False, return_indices=True)
        self._fields: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()

    def _graph(self, free: np.ndarray):
        """Sparse (n, n) matrix of 8-connected edges between free cells, weight = length x mean cell cost."""
        nx, ny = free.shape
        ids = np.arange(nx * ny).reshape(nx, ny)
        src, dst, weight = [], [], []
        for dx, dy in ((1, 0), (0, 1), (1, 1), (1, -1)):
            a = (slice(0, nx - dx), slice(max(0, -dy), ny - max(0, dy)))  # cells (ix, iy)
            b = (slice(dx, nx), slice(max(0, dy), ny - max(0, -dy)))  # their neighbours (ix + dx, iy + dy)
            ok = free[a] & free[b]
            if dx and dy:  # no corner cutting: both cells beside the diagonal must be free
                ok &= free[a[0], b[1]] & free[b[0], a[1]]
            src.append(ids[a][ok])
            dst.append(ids[b][ok])
            weight.append(np.hypot(dx, dy) * self.grid.resolution * (self.cell_cost[a][ok] + self.cell_cost[b][ok]) / 2)
        src, dst, weight = (np.concatenate(v) for v in (src, dst, weight))
        return coo_matrix((weight, (src, dst)), shape=(nx * ny, nx * ny)).tocsr()

    def _snap(self, xy: np.ndarray) -> int:
        """Node id of the free cell nearest to the world position xy (2,)."""
        ix, iy = self.grid.cell_of(xy)
        return int(self._nearest_free[0, ix, iy] * self.grid.shape[1] + self._nearest_free[1, ix, iy])

    def _field(self, goal_node: int) -> tuple[np.ndarray, np.ndarray]:
        """(cost-to-go (n,), predecessor towards the goal (n,)) for `goal_node`, cached."""
        if goal_node in self._fields:
            self._fields.move_to_end(goal_node)
        else:
            self._fields[goal_node] = dijkstra(self.graph, directed=False, indices=goal_node, return_predecessors=True)
            if len(self._fields) > self.config.cache_size:
                self._fields.popitem(last=False)
        return self._fields[goal_node]

    def cost_field(self, goal) -> np.ndarray:
        """(nx, ny) cost of the grid path from every cell to `goal` (2,) (snapped to the nearest free cell), m;
        inf where there is none."""
        return self._field(self._snap(_point("goal", goal)))[0].reshape(self.grid.shape)

    def cost(self, start, goal) -> float:
        """Cost of the grid path (soft-cost-weighted length, m) from `start` (2,) to `goal` (2,); inf if none."""
        start, goal = _point("start", start), _point("goal", goal)
        return float(self._field(self._snap(goal))[0][self._snap(start)])

    def grid_path(self, start, goal) -> np.ndarray:
        """Cells (L, 2) int64 of the least-cost 8-connected path from start's cell to goal's cell (snapped to the
        nearest free cells). Raises ScenarioError when the goal is unreachable."""
        start, goal = _point("start", start), _point("goal", goal)
        goal_node, node = self._snap(goal), self._snap(start)
        cost_to_go, predecessor = self._field(goal_node)
        if not np.isfinite(cost_to_go[node]):
            raise ScenarioError(f"no collision-free path from start {start.tolist()} to goal {goal.tolist()} on the "
                                f"{self.grid.shape} grid (inflation {self.grid.inflation} m)")
        nodes = [node]
        while node != goal_node:
            node = int(predecessor[node])
            nodes.append(node)
        return np.stack(np.unravel_index(np.array(nodes), self.grid.shape), axis=1)

    def plan(self, start, goal) -> np.ndarray:
        """World-frame path (L, 2) from `start` (2,) to `goal` (2,): first point start, last point goal."""
        start, goal = _point("start", start), _point("goal", goal)
        cells = self.grid_path(start, goal)
        if len(cells) == 1:
            return np.stack([start, goal])
        path = self.grid.centre_of(cells)  # (L, 2)
        if self.config.shortcut:
            path = path[self._shortcut(cells)]
        path[0], path[-1] = start, goal
        return self._resample(path) if self.config.shortcut else path

    def _shortcut(self, cells: np.ndarray) -> np.ndarray:
        """Indices of the grid-path vertices kept by greedy string pulling: from each kept vertex, jump to the
        farthest vertex within the window whose straight segment crosses only free cells no costlier than the
        grid path between them."""
        grid = self.grid
        centres = grid.centre_of(cells)  # (L, 2)
        along_cost = self.cell_cost[cells[:, 0], cells[:, 1]]  # (L,)
        samples = np.linspace(0.0, 1.0, 4 * self.config.shortcut_window + 1)  # (S,) spacing < 0.36 cells
        keep, i, last = [0], 0, len(cells) - 1
        while i < last:
            j = np.arange(i + 2, min(last, i + self.config.shortcut_window) + 1)  # candidates beyond i + 1
            best = i + 1
            if j.size:
                pts = centres[i] + samples[None, :, None] * (centres[j] - centres[i])[:, None, :]  # (J, S, 2)
                seg = ((pts - grid.origin) / grid.resolution).astype(np.int64)  # (J, S, 2) cells (inside the grid)
                seg_cost = self._blocked_cost.take(seg[..., 0] * grid.shape[1] + seg[..., 1]).max(axis=1)  # (J,)
                worst = np.maximum.accumulate(along_cost[i:j[-1] + 1])[j - i]  # (J,) max cost on the grid path
                ok = np.flatnonzero(seg_cost <= worst + 1e-9)
                if ok.size:
                    best = int(j[ok[-1]])
            keep.append(best)
            i = best
        return np.array(keep)

    def _resample(self, vertices: np.ndarray) -> np.ndarray:
        """The polyline `vertices` (V, 2) with points inserted about one grid resolution apart: (L, 2)."""
        seg = np.diff(vertices, axis=0)  # (V-1, 2)
        n = np.maximum(np.ceil(np.hypot(seg[:, 0], seg[:, 1]) / self.grid.resolution).astype(np.int64), 1)
        frac = (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)) / np.repeat(n, n)  # (L-1,) in [0, 1)
        pts = np.repeat(vertices[:-1], n, axis=0) + frac[:, None] * np.repeat(seg, n, axis=0)
        return np.concatenate([pts, vertices[-1:]])


def subgoal_on_path(path, position, lookahead: float = 3.0) -> np.ndarray:
    """The point (2,) `lookahead` metres along `path` (L, 2) beyond the path point closest to `position` (2,)
    (the closest point on the polyline, not only its vertices); the path's last point when that is nearer."""
    path = np.asarray(path, dtype=np.float64)
    if path.ndim != 2 or path.shape[1] != 2 or len(path) == 0:
        raise CrowdFMError(f"path must have shape (L >= 1, 2), got {path.shape}")
    check_finite("path", path)
    position = _point("position", position)
    if not (np.isfinite(lookahead) and lookahead >= 0):
        raise ConfigError(f"lookahead must be a finite number >= 0, got {lookahead!r}")
    if len(path) == 1:
        return path[0].copy()
    seg = np.diff(path, axis=0)  # (L-1, 2)
    seg_len2 = np.einsum("ij,ij->i", seg, seg)  # (L-1,)
    t = np.clip(np.einsum("ij,ij->i", position - path[:-1], seg) / np.maximum(seg_len2, 1e-300), 0.0, 1.0)
    foot = path[:-1] + t[:, None] * seg  # (L-1, 2) closest point on each segment
    k = int(np.argmin(np.einsum("ij,ij->i", foot - position, foot - position)))
    arc = np.concatenate([[0.0], np.cumsum(np.sqrt(seg_len2))])  # (L,) arc length at each vertex
    target = arc[k] + t[k] * np.sqrt(seg_len2[k]) + lookahead
    if target >= arc[-1]:
        return path[-1].copy()
    return np.array([np.interp(target, arc, path[:, 0]), np.interp(target, arc, path[:, 1])])
