"""BARN obstacle layouts as crowdfm scenarios, with a seeded crowd added (ARCHITECTURE.md "Simulator").

The shared file ``barn/barn_cylinder_grids.npz`` holds the 300 BARN worlds' cylinder grids, uint8
(300, 30, 31): column 0 is the containment wall (dropped), rows 0 and 29 are BARN's side walls, and cylinders
the world writer left out inside solid blocks are filled back (``binary_fill_holes``). Each occupied 0.15 m cell
becomes part of an outline: the boundary edges between occupied and free cells, collinear runs merged.

Frame: x = column x 0.15 m (BARN's direction of travel, from one open end to the other), y = row x 0.15 m.
The side walls are extended over a free margin before and after the field, where the robot starts and ends.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from crowdfm.errors import ScenarioError
from crowdfm.paths import shared_subdir
from crowdfm.sim.built import built_scenario, check_agents
from crowdfm.sim.scenario import AgentCluster, Scenario, Waypoint

CELL = 0.15
"""BARN grid cell size, m"""
MARGIN = 2.0
"""free space added before and after the obstacle field, m"""
GRID_FILE = "barn_cylinder_grids.npz"


def load_barn_grid(index: int) -> np.ndarray:
    """(30, 30) bool occupancy of BARN world `index` (row = y, column = x), holes filled."""
    folder = shared_subdir("barn")
    path = None if folder is None else folder / GRID_FILE
    if path is None or not path.is_file():
        where = "no shared data folder found (set CROWDFM_DATA)" if folder is None else f"looked for {path}"
        raise ScenarioError(f"BARN layouts are not available: {where}")
    grids = np.load(path)["grids"]  # (300, 30, 31) uint8
    if not (isinstance(index, (int, np.integer)) and 0 <= index < len(grids)):
        raise ScenarioError(f"BARN index must be an integer in [0, {len(grids) - 1}], got {index!r}")
    return ndimage.binary_fill_holes(grids[index, :, 1:].astype(bool))


def grid_outline(occupied: np.ndarray, cell: float = CELL) -> np.ndarray:
    """Wall segments (W, 4) along the boundary of the occupied cells of a (rows, cols) grid; cell (r, c)
    spans x in [c, c+1] * cell, y in [r, r+1] * cell. Collinear boundary edges are merged into one segment."""
    padded = np.pad(occupied.astype(bool), 1)
    segments = []
    # horizontal edges: between rows r-1 and r (padded rows r and r+1), at y = r * cell
    horizontal = padded[1:, 1:-1] != padded[:-1, 1:-1]  # (rows + 1, cols)
    for r, c0, c1 in _runs(horizontal):
        segments.append([c0 * cell, r * cell, c1 * cell, r * cell])
    vertical = padded[1:-1, 1:] != padded[1:-1, :-1]  # (rows, cols + 1)
    for c, r0, r1 in _runs(vertical.T):
        segments.append([c * cell, r0 * cell, c * cell, r1 * cell])
    return np.asarray(segments, dtype=np.float64).reshape(-1, 4)


def _runs(edges: np.ndarray):
    """(line, start, end) of every maximal run of True along axis 1 of a (lines, n) bool array."""
    padded = np.pad(edges, ((0, 0), (1, 1)))
    change = np.diff(padded.astype(np.int8), axis=1)  # (lines, n + 1)
    for line in range(edges.shape[0]):
        starts, ends = np.flatnonzero(change[line] == 1), np.flatnonzero(change[line] == -1)
        yield from ((line, s, e) for s, e in zip(starts, ends))


def barn_scenario(index: int, agents: int = 10, seed: int = 0, start=None, goal=None) -> Scenario:
    """BARN world `index` with `agents` pedestrians walking between seeded waypoints in its free space."""
    check_agents(agents)
    occupied = load_barn_grid(index)
    rows, cols = occupied.shape
    width, height = cols * CELL, rows * CELL
    side_walls = [[-MARGIN, 0.0, 0.0, 0.0], [width, 0.0, width + MARGIN, 0.0],
                  [-MARGIN, height, 0.0, height], [width, height, width + MARGIN, height]]
    walls = np.concatenate([grid_outline(occupied), np.asarray(side_walls)])
    rng = np.random.default_rng(seed)
    waypoints, clusters = _crowd(occupied, agents, rng)
    mid = height / 2
    return built_scenario(f"barn_{index}", walls, waypoints, clusters, f"BARN world {index} ({GRID_FILE}), crowd seed {seed}",
                          start=start if start is not None else (-MARGIN * 0.75, mid),
                          goal=goal if goal is not None else (width + MARGIN * 0.75, mid))


def _crowd(occupied: np.ndarray, agents: int, rng: np.random.Generator):
    """Waypoints in clear free space (margins included) and clusters of about 3 walking between them."""
    rows, cols = occupied.shape
    pad = int(round(MARGIN / CELL))
    field = np.pad(occupied, ((0, 0), (pad, pad)))  # (rows, cols + 2 pad): margins are free
    field[[0, -1], :] = True  # side walls over the margins too
    clear = ndimage.distance_transform_edt(~field) * CELL > 0.6  # room for a pedestrian
    free_r, free_c = np.nonzero(clear)
    if agents and len(free_r) == 0:
        raise ScenarioError("BARN world has no free space for pedestrians")

    def free_point():
        k = rng.integers(len(free_r))
        return (free_c[k] - pad + 0.5) * CELL, (free_r[k] + 0.5) * CELL

    n_waypoints = 6
    waypoints = {f"wp{k}": Waypoint(f"wp{k}", *free_point(), r=0.5) for k in range(n_waypoints)}
    clusters = []
    sizes = [3] * (agents // 3) + ([agents % 3] if agents % 3 else [])
    for n in sizes:
        x, y = free_point()
        route = rng.choice(n_waypoints, size=3, replace=False)
        clusters.append(AgentCluster(x, y, n, 0.6, 0.6, 0, [("waypoint", f"wp{k}") for k in route]))
    return waypoints, clusters
