"""The robot's start and goal picked on the map, for worlds that give none (`crowdfm run --start auto --goal auto`,
the default for a world with no robot_start / robot_goal waypoints, no paper default and, for the start, no robot
agent; `crowdfm.sim.scenario.finish_scenario` calls this).

    start, goal = auto_endpoints(scenario, seed)              # both picked
    start, goal = auto_endpoints(scenario, seed, start=s)     # a goal far from the given start

Candidates are the cells of the world's occupancy grid (the walls inflated by the robot radius over the
scenario's bounds, as `World` builds it for the global path) that
1. keep AUTO_CLEARANCE beyond the robot radius from every wall,
2. lie on the walkable area (`crowd.WalkableArea`: reachable from a waypoint or queue, so not inside a pillar
   or outside the building),
3. lie farther than SPAWN_MARGIN from every agent cluster's spawn box (so that the robot starts neither among
   the pedestrians nor where a source adds new ones);
when no cell passes, rule 3 is dropped, then rule 1 is relaxed to one grid cell. From a random candidate A of the
largest 8-connected set, the start is a random candidate whose global-path cost (`GlobalPlanner.cost_field`) from
A is at least FAR_SHARE of the largest such cost, and the goal a random candidate at least FAR_SHARE of the
largest cost from the start: a double sweep, which finds the two ends of about the longest path on the map. A
given start (goal) replaces the first sweep. Every draw comes from numpy.random.default_rng([seed, STREAM]), so a
seed always gives the same pair.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import ndimage

from crowdfm.errors import ScenarioError
from crowdfm.sim.crowd import WalkableArea
from crowdfm.sim.global_path import GlobalPlanner, OccupancyGrid
from crowdfm.sim.scenario import GRID_RESOLUTION, ROBOT_RADIUS, Scenario, nearest_walls

AUTO_CLEARANCE = 0.3
"""picked points keep this far beyond the robot radius from every wall, m"""
SPAWN_MARGIN = 0.5
"""picked points keep this far from every agent cluster's spawn box, m"""
FAR_SHARE = 0.9
"""a picked point's path cost from the other is at least this share of the largest one"""
STREAM = 0x5E1EC7
"""second word of the seed of the pick's generator (apart from the crowd's and the sensors' streams)"""


def candidate_cells(scenario: Scenario, grid: OccupancyGrid, robot_radius: float = ROBOT_RADIUS,
                    start=None, goal=None) -> np.ndarray:
    """(nx, ny) bool over `grid`: the cells a start or goal may be picked from (module docstring, rules 1-3);
    a given `start` / `goal` (2,) seeds the walkable area as well."""
    centres = grid.centre_of(np.stack(np.indices(grid.shape), axis=-1))  # (nx, ny, 2)
    seeded = dataclasses.replace(scenario, start=start, goal=goal)
    area = WalkableArea.of(seeded, np.asarray(scenario.walls, dtype=np.float64).reshape(-1, 4))
    walkable = area.contains(centres.reshape(-1, 2)).reshape(grid.shape)
    away = np.ones(grid.shape, dtype=bool)
    for c in scenario.agents:
        if c.n:
            inside = (np.abs(centres[..., 0] - c.x) <= c.dx / 2 + SPAWN_MARGIN) & \
                     (np.abs(centres[..., 1] - c.y) <= c.dy / 2 + SPAWN_MARGIN)
            away &= ~inside
    # the distance to the walls exactly (the grid's misses walls on its edge), for the free walkable cells only
    clearance = np.zeros(grid.shape)  # (nx, ny)
    free = ~grid.occupied & walkable
    walls = np.asarray(scenario.walls, dtype=np.float64).reshape(-1, 4)
    clearance[free] = nearest_walls(centres[free], walls)[2] if len(walls) else np.inf
    clear = clearance > robot_radius + AUTO_CLEARANCE
    for cells in (clear & away, clear, clearance > robot_radius + grid.resolution):
        if cells.any():
            return cells
    raise ScenarioError(f"scenario {scenario.name} ({scenario.source}): no place on the map keeps the robot radius "
                        f"{robot_radius:g} m from the walls on the walkable area, so no start or goal can be picked; "
                        "give them with --start X Y --goal X Y")


def _far(planner: GlobalPlanner, cells: np.ndarray, origin: np.ndarray, rng: np.random.Generator,
         scenario: Scenario) -> np.ndarray:
    """A random point (2,) among the `cells` (nx, ny) whose path cost from `origin` (2,) is >= FAR_SHARE of the
    largest."""
    cost = planner.cost_field(origin)  # (nx, ny)
    reach = cells & np.isfinite(cost)
    if not reach.any():
        raise ScenarioError(f"scenario {scenario.name} ({scenario.source}): no place the robot can reach from "
                            f"({origin[0]:g}, {origin[1]:g}) is free to be picked as its start or goal; give them "
                            "with --start X Y --goal X Y")
    far = np.argwhere(reach & (cost >= FAR_SHARE * cost[reach].max()))  # (K, 2) in index order
    return planner.grid.centre_of(far[rng.integers(len(far))])


def auto_endpoints(scenario: Scenario, seed: int, start=None, goal=None, robot_radius: float = ROBOT_RADIUS,
                   resolution: float = GRID_RESOLUTION) -> tuple[np.ndarray, np.ndarray]:
    """(start (2,), goal (2,)): those given, the others picked from `seed` (module docstring)."""
    if start is not None and goal is not None:
        return np.asarray(start, dtype=np.float64), np.asarray(goal, dtype=np.float64)
    grid = OccupancyGrid.from_walls(scenario.walls, scenario.bounds, resolution=resolution, inflation=robot_radius)
    planner = GlobalPlanner(grid)
    cells = candidate_cells(scenario, grid, robot_radius, start, goal)
    rng = np.random.default_rng([int(seed), STREAM])
    if start is None and goal is None:
        labels, _ = ndimage.label(cells, structure=np.ones((3, 3)))
        biggest = 1 + int(np.argmax(np.bincount(labels.ravel())[1:]))
        members = np.argwhere(labels == biggest)  # (K, 2)
        first = grid.centre_of(members[rng.integers(len(members))])
        start = _far(planner, cells, first, rng, scenario)
    if goal is None:
        goal = _far(planner, cells, np.asarray(start, dtype=np.float64), rng, scenario)
    else:
        start = _far(planner, cells, np.asarray(goal, dtype=np.float64), rng, scenario)
    return np.asarray(start, dtype=np.float64), np.asarray(goal, dtype=np.float64)
